"""Exact collisions on non-manifold meshes (real scans): closed proxies per class.

Hand-made meshes that manifold3d refuses (a flipped face, a hole) are placed among
several objects with `collision: mesh`; sampling must succeed and no two placed objects
may interpenetrate, checked with an independent oracle (point containment in the
convex solids the meshes bound).
"""

from __future__ import annotations

import itertools
import logging
import pickle
import re

import numpy as np
import pytest
import trimesh

from synthgen.assets.measure import CollisionMeshError, collision_proxy, mesh_diameter
from synthgen.dataset.shard_task import NON_RETRYABLE
from synthgen.scene.config import CameraConfig, PoseConfig
from synthgen.scene.poses import (
    ObjectGeometry,
    objects_interpenetrate,
    sample_rng,
    sample_scene_poses,
    translation_bounds,
)

SIZE = 0.03  # metres
CAMERA = CameraConfig(640, 480, ((600.0, 0.0, 319.5), (0.0, 600.0, 239.5), (0.0, 0.0, 1.0)))


def flipped_box() -> tuple[np.ndarray, np.ndarray]:
    """A closed box with one face's winding flipped: trimesh calls it watertight, manifold3d refuses it."""
    box = trimesh.creation.box((SIZE, SIZE, SIZE))
    faces = box.faces.copy()
    faces[0] = faces[0][::-1]
    return np.asarray(box.vertices), faces


def holed_box() -> tuple[np.ndarray, np.ndarray]:
    """A box with one triangle missing (a hole)."""
    box = trimesh.creation.box((SIZE, 0.8 * SIZE, 0.6 * SIZE))
    return np.asarray(box.vertices), box.faces[1:]


def holed_sphere() -> tuple[np.ndarray, np.ndarray]:
    """A sphere with a hole too large for trimesh's fill_holes: its proxy is the convex hull."""
    sphere = trimesh.creation.icosphere(2, 0.5 * SIZE)
    return np.asarray(sphere.vertices), sphere.faces[8:]


def geometry(name: str, vertices: np.ndarray, faces: np.ndarray) -> ObjectGeometry:
    tm = trimesh.Trimesh(vertices, faces, process=False)
    radius = float(np.linalg.norm(vertices, axis=1).max())
    return ObjectGeometry(name, vertices, faces, radius, mesh_diameter(vertices), bool(tm.is_volume))


def test_manifold3d_refuses_the_test_meshes_as_they_are():
    import manifold3d

    for vertices, faces in (flipped_box(), holed_box(), holed_sphere()):
        mesh = manifold3d.Mesh(vert_properties=vertices.astype(np.float32), tri_verts=faces.astype(np.uint32))
        with pytest.raises(manifold3d.ManifoldError):
            manifold3d.Manifold(mesh)


def test_proxy_kind_per_mesh_and_one_warning_per_class(caplog):
    box = trimesh.creation.box((SIZE, SIZE, SIZE))
    assert collision_proxy(box.vertices, box.faces, "good").kind == "mesh"
    inside_out = collision_proxy(box.vertices, box.faces[:, ::-1], "inside_out")
    assert inside_out.kind == "repaired" and inside_out.manifold.volume() == pytest.approx(SIZE**3, rel=1e-4)
    with caplog.at_level(logging.WARNING, logger="synthgen.assets.measure"):
        geom = geometry("flipped", *flipped_box())
        assert geom.collision_proxy().kind == "repaired"
        assert geom.manifold().volume() == pytest.approx(SIZE**3, rel=1e-4)
        geom.collision_proxy()  # cached: no second warning
        holed = collision_proxy(*holed_box(), "holed")
        assert holed.kind == "repaired" and holed.manifold.volume() == pytest.approx(0.48 * SIZE**3, rel=1e-4)
        hull = collision_proxy(*holed_sphere(), "hull")
        assert hull.kind == "convex_hull" and hull.manifold.volume() > 0
    warned = [r.getMessage() for r in caplog.records]
    assert sum("'flipped'" in m for m in warned) == 1
    assert any("'hull'" in m and "convex hull" in m for m in warned)


def test_a_mesh_that_cannot_be_intersected_raises_a_non_retryable_error_naming_the_class():
    flat = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], dtype=np.float64)
    with pytest.raises(CollisionMeshError, match=r"'flat_card'.*pose\.collision: sphere"):
        collision_proxy(flat, np.array([[0, 1, 2], [1, 3, 2]]), "flat_card")
    error = pickle.loads(pickle.dumps(CollisionMeshError("class 'x': ...")))  # crosses process boundaries
    assert isinstance(error, NON_RETRYABLE)


def depth_inside(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Depth of each point inside the convex solid the posed vertices bound (< 0: outside), metres."""
    from scipy.spatial import ConvexHull

    planes = ConvexHull(vertices @ np.asarray(R).T + t).equations  # unit outward normals, n.x + d <= 0 inside
    return -(points @ planes[:, :3].T + planes[:, 3]).max(axis=1)


def solid_points(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, count: int, rng) -> np.ndarray:
    """Points uniformly inside the (convex) solid the posed vertices bound."""
    posed = vertices @ np.asarray(R).T + t
    points = rng.uniform(posed.min(axis=0), posed.max(axis=0), (count, 3))
    return points[depth_inside(vertices, R, t, points) > 0]


@pytest.mark.parametrize("seed", [0, 1])
def test_non_manifold_meshes_are_placed_without_interpenetration(seed):
    meshes = {"flipped": flipped_box(), "holed": holed_box(), "sphere": holed_sphere()}
    geometries = {n: geometry(n, *m) for n, m in meshes.items()}
    camera = CAMERA
    # A small box of translations: many proposals collide, so the exact test decides often.
    pose = PoseConfig(mode="box", x=(-0.03, 0.03), y=(-0.03, 0.03), z=(0.4, 0.44), min_in_view=0.0,
                      max_attempts=5000)  # fmt: skip
    bounds = {n: translation_bounds(pose, camera, g) for n, g in geometries.items()}
    classes = tuple(geometries)
    rng = sample_rng(seed, 0, 0)
    placed = sample_scene_poses(rng, geometries, bounds, classes, (6, 6), pose)
    assert len(placed) == 6
    check_rng = np.random.default_rng(seed)
    near_pairs = 0
    for a, b in itertools.combinations(placed, 2):
        ga, gb = geometries[a.name], geometries[b.name]
        if np.linalg.norm(a.t - b.t) < ga.radius + gb.radius:
            near_pairs += 1
        inside_a = solid_points(ga.vertices, a.R, a.t, 20000, check_rng)
        assert len(inside_a) > 1000
        # Oracle: all three solids are convex, so a point of A strictly inside B means overlap.
        depth = depth_inside(gb.vertices, b.R, b.t, inside_a)
        assert not np.any(depth > 1e-5), f"{a.name} and {b.name} interpenetrate by {depth.max()} m"
    assert near_pairs > 0, "no pair had meeting bounding spheres: the exact test was never exercised"


def test_exact_test_rejects_overlap_and_accepts_separation_for_non_manifold_meshes():
    a, b = geometry("flipped", *flipped_box()), geometry("sphere", *holed_sphere())
    eye = np.eye(3)
    assert objects_interpenetrate(a, eye, np.zeros(3), b, eye, np.array([0.02, 0, 0]))
    # Spheres meet (radii 0.026 + 0.015 > 0.035) but the solids are 5 mm apart: not a collision.
    assert not objects_interpenetrate(a, eye, np.zeros(3), b, eye, np.array([0.035, 0, 0]))
    assert objects_interpenetrate(a, eye, np.zeros(3), b, eye, np.array([0.035, 0, 0]), exact=False)


def test_sphere_collision_still_works_and_builds_no_proxy():
    flat = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], dtype=np.float64) - 0.01
    card = geometry("card", flat, np.array([[0, 1, 2], [1, 3, 2]]))
    geometries = {"card": card, "box": geometry("box", *flipped_box())}
    camera = CAMERA
    pose = PoseConfig(mode="box", x=(-0.05, 0.05), y=(-0.05, 0.05), z=(0.4, 0.5), min_in_view=0.0,
                      max_attempts=5000, collision="sphere")  # fmt: skip
    bounds = {n: translation_bounds(pose, camera, g) for n, g in geometries.items()}
    placed = sample_scene_poses(sample_rng(3, 0, 0), geometries, bounds, tuple(geometries), (4, 4), pose)
    assert len(placed) == 4
    for p, q in itertools.combinations(placed, 2):
        assert np.linalg.norm(p.t - q.t) >= geometries[p.name].radius + geometries[q.name].radius
    assert all("_collision_proxy" not in g.__dict__ for g in geometries.values())


def test_render_stops_at_once_on_a_mesh_that_cannot_be_collision_tested(tmp_path, monkeypatch):
    import json
    from dataclasses import replace
    from pathlib import Path

    from synthgen.assets import importer
    from synthgen.assets.importer import import_mesh
    from synthgen.dataset.pipeline import run_render
    from synthgen.scene.config import load_scene_config

    card = np.array([[0, 0, 0], [0.03, 0, 0], [0, 0.03, 0], [0.03, 0.03, 0]], dtype=np.float64)
    trimesh.Trimesh(card, [[0, 1, 2], [1, 3, 2]], process=False).export(tmp_path / "card.ply")
    # `synthgen assets import` refuses a card now (no solid stand-in); an asset that never went
    # through it (hand-written metadata, a BOP model) must still stop the render at once.
    monkeypatch.setattr(importer, "check_closed", lambda *args: None)
    import_mesh(tmp_path / "card.ply", "card", into=tmp_path / "user", clean=False, points=100)
    cfg = load_scene_config(Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml")
    cfg = replace(
        cfg,
        objects=replace(cfg.objects, classes=("card",), count=(2, 2), asset_dirs=(str(tmp_path / "user"),)),
        pose=replace(cfg.pose, mode="box", x=(0.0, 0.0), y=(0.0, 0.0), z=(0.3, 0.3), min_in_view=0.0),
        output=replace(cfg.output, images=8, shard_size=2),
        render=replace(cfg.render, renderer="mitsuba"),
    )
    stopped = re.escape("render stopped: shard-000000.tar: CollisionMeshError: class 'card'")
    with pytest.raises(RuntimeError, match=stopped) as err:
        run_render(cfg, tmp_path / "out", workers=1, progress=False)
    assert "shard-000001" not in str(err.value) and "after 3 tries" not in str(err.value)
    manifest = json.loads((tmp_path / "out" / "dataset.json").read_text())
    assert manifest["state"] == "incomplete" and manifest["shards"] == {}
