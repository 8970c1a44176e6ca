from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from synthgen.scene.config import ConfigError, parse_scene_config
from synthgen.scene.poses import (
    ScenePoseSampler,
    object_geometry,
    objects_interpenetrate,
    sample_in_view_pose,
    sample_rng,
    translation_bounds,
)

KINECT_CROP = {"preset": "kinect_v2_color_crop"}


def scene(classes, count=(1, 1), camera=None, **pose):
    data = {"camera": camera or KINECT_CROP, "objects": {"classes": list(classes), "count": list(count)}}
    if pose:
        data["pose"] = pose
    return parse_scene_config(data, "test.yaml")


def oracle_in_view(vertices, faces, R, t, K, width, height):
    """Independent in_view_fract: OpenCV projection, then a scanline fill with row-wise
    difference arrays (pixel centres at integer coordinates), on an unbounded canvas."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    uv, _ = cv2.projectPoints(vertices.astype(np.float64), rvec, np.asarray(t, np.float64), K, None)
    uv = uv.reshape(-1, 2)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 1
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    tri = uv[faces] - [u0, v0]
    rows_lo = np.ceil(tri[:, :, 1].min(axis=1)).astype(int)
    rows_hi = np.floor(tri[:, :, 1].max(axis=1)).astype(int)
    n_rows = np.maximum(rows_hi - rows_lo + 1, 0)
    tri_idx = np.repeat(np.arange(len(tri)), n_rows)
    row = rows_lo[tri_idx] + np.arange(n_rows.sum()) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
    xs = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        p, q = tri[tri_idx, i], tri[tri_idx, j]
        lo, hi = np.minimum(p[:, 1], q[:, 1]), np.maximum(p[:, 1], q[:, 1])
        valid = (row >= lo) & (row <= hi) & (hi > lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = p[:, 0] + (row - p[:, 1]) * (q[:, 0] - p[:, 0]) / (q[:, 1] - p[:, 1])
        xs.append(np.where(valid, x, np.nan))
    xs = np.stack(xs, axis=1)
    ok = np.isfinite(xs).any(axis=1)
    left = np.ceil(np.nanmin(np.where(ok[:, None], xs, 0), axis=1)).astype(int)
    right = np.floor(np.nanmax(np.where(ok[:, None], xs, 0), axis=1)).astype(int)
    ok &= left <= right
    diff = np.zeros((v1 - v0 + 1, u1 - u0 + 3), dtype=np.int32)
    np.add.at(diff, (row[ok], left[ok]), 1)
    np.add.at(diff, (row[ok], right[ok] + 1), -1)
    covered = np.cumsum(diff, axis=1)[:, :-1] > 0
    vv, uu = np.nonzero(covered)
    uu, vv = uu + u0, vv + v0
    inside = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    return inside.sum() / len(uu)


def test_oracle_agrees_with_opencv_polygon_fill(registry):
    geom = object_geometry(registry, "die")
    cfg = scene(["die"])
    K = cfg.camera.K_array
    rng = np.random.default_rng(0)
    from synthgen.core.geometry import random_rotations

    for _ in range(3):
        R = random_rotations(rng)
        t = np.array([0.11, 0.05, 0.3])  # near the right edge: partly outside
        rvec, _ = cv2.Rodrigues(R)
        uv, _ = cv2.projectPoints(geom.vertices, rvec, t, K, None)
        canvas = np.zeros((700, 900), np.uint8)
        for tri in uv.reshape(-1, 2)[geom.faces]:
            cv2.fillConvexPoly(canvas, np.round(tri * 16).astype(np.int32), 1, shift=4)
        reference = canvas[:480, :640].sum() / canvas.sum()
        assert abs(oracle_in_view(geom.vertices, geom.faces, R, t, K, 640, 480) - reference) < 0.03


@pytest.mark.slow
def test_hundreds_of_poses_of_every_class_meet_min_in_view_by_independent_projection(registry):
    # 400 poses a class (5,200 in all, about 30 ms each with the oracle): enough to reach the image border.
    for name in registry.names():
        cfg = scene([name])
        sampler = ScenePoseSampler(cfg, registry)
        geom = sampler.geometries[name]
        K = cfg.camera.K_array
        worst = 1.0
        for index in range(400):
            (placed,) = sampler.sample(shard=0, index=index)
            fract = oracle_in_view(geom.vertices, geom.faces, placed.R, placed.t, K, 640, 480)
            assert abs(fract - placed.in_view_fract) < 1e-3, (name, index)
            worst = min(worst, fract)
        assert worst >= cfg.pose.min_in_view, name
        assert worst < 0.95, f"{name}: no pose near the image border was ever drawn"


def test_frustum_translations_lie_in_bounds_that_grow_with_depth(registry):
    cfg = scene(["die"], z=[0.1, 0.8])
    sampler = ScenePoseSampler(cfg, registry)
    bounds = sampler.bounds["die"]
    (xl1, xh1), _ = bounds.lateral(0.1)
    (xl2, xh2), _ = bounds.lateral(0.8)
    assert xh2 - xl2 == pytest.approx(8 * (xh1 - xl1))
    K = cfg.camera.K_array
    for index in range(300):
        (p,) = sampler.sample(0, index)
        assert bounds.contains(p.t)
        u, v, w = K @ p.t
        assert -0.5 <= u / w <= 639.5 and -0.5 <= v / w <= 479.5


def test_box_mode_respects_its_literal_bounds(registry):
    box = {"mode": "box", "x": [-0.02, 0.05], "y": [-0.03, 0.01], "z": [0.3, 0.45]}
    sampler = ScenePoseSampler(scene(["die"], **box), registry)
    t = np.array([sampler.sample(0, i)[0].t for i in range(500)])
    for axis, key in enumerate("xyz"):
        lo, hi = box[key]
        assert t[:, axis].min() >= lo and t[:, axis].max() <= hi
        assert t[:, axis].min() < lo + 0.1 * (hi - lo) and t[:, axis].max() > hi - 0.1 * (hi - lo)


def test_auto_depth_runs_from_fully_in_view_to_min_diameter_px(registry):
    cfg = scene(["die"], min_diameter_px=40)
    sampler = ScenePoseSampler(cfg, registry)
    z_lo, z_hi = sampler.bounds["die"].z
    geom = sampler.geometries["die"]
    fx = cfg.camera.K[0][0]
    assert z_hi == pytest.approx(fx * geom.diameter / 40)
    # at z_lo the bounding sphere just fits the narrower (vertical) half field of view
    half_fov = np.arctan(240.0 / cfg.camera.K[1][1])
    assert z_lo == pytest.approx(geom.radius / np.sin(half_fov))


def test_same_seed_gives_bit_identical_poses_in_any_order(registry):
    cfg = scene(["die"], count=(1, 5))
    a, b = ScenePoseSampler(cfg, registry), ScenePoseSampler(cfg, registry)
    forward = [a.sample(3, i) for i in range(10)]
    backward = [b.sample(3, i) for i in reversed(range(10))][::-1]
    for x, y in zip(forward, backward, strict=True):
        assert len(x) == len(y)
        for p, q in zip(x, y, strict=True):
            assert p.R.tobytes() == q.R.tobytes() and p.t.tobytes() == q.t.tobytes()
    other = a.sample(3, 0, seed=cfg.seed + 1)
    assert other[0].t.tobytes() != forward[0][0].t.tobytes()
    assert a.sample(4, 0)[0].t.tobytes() != forward[0][0].t.tobytes()


def test_each_seed_path_has_its_own_stream_and_the_same_path_the_same_stream():
    def draws(seed, shard, index):
        return sample_rng(seed, shard, index).random(8)

    paths = [(5, 1, 2), (5, 2, 1), (5, 1, 3), (5, 12, 3), (5, 1, 23), (6, 1, 2), (5, 0, 0), (0, 5, 0)]
    streams = [draws(*p) for p in paths]
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            assert not np.intersect1d(streams[i], streams[j]).size, (paths[i], paths[j])
    # The same path gives the same stream, whatever was drawn in between and in whichever order.
    again = [draws(*p) for p in reversed(paths)][::-1]
    for p, a, b in zip(paths, streams, again, strict=True):
        assert np.array_equal(a, b), p


def test_a_scene_sample_regenerated_alone_equals_the_one_drawn_in_sequence(registry):
    cfg = scene(["die"], count=(2, 3))
    in_sequence = ScenePoseSampler(cfg, registry)
    drawn = [in_sequence.sample(7, i) for i in range(6)]
    alone = ScenePoseSampler(cfg, registry).sample(7, 4)
    assert [p.R.tobytes() + p.t.tobytes() for p in alone] == [p.R.tobytes() + p.t.tobytes() for p in drawn[4]]
    assert len({tuple(p[0].t) for p in drawn}) == len(drawn)  # and the samples differ from each other


def test_interpenetration_is_exact_beyond_the_bounding_spheres(registry):
    die = object_geometry(registry, "die")
    eye = np.eye(3)
    assert objects_interpenetrate(die, eye, [0, 0, 0.3], die, eye, [0.0, 0, 0.3])
    assert objects_interpenetrate(die, eye, [0, 0, 0.3], die, eye, [0.015, 0, 0.3])
    # side by side with a 0.5 mm gap: bounding spheres overlap, the cubes do not
    assert not objects_interpenetrate(die, eye, [0, 0, 0.3], die, eye, [0.0165, 0, 0.3])
    assert not objects_interpenetrate(die, eye, [0, 0, 0.3], die, eye, [0.1, 0, 0.3])


@pytest.mark.slow
def test_multi_object_samples_never_interpenetrate(registry):
    toys = [n for n in registry.names() if n != "die"]
    box = {"mode": "box", "x": [-0.1, 0.1], "y": [-0.07, 0.07], "z": [0.5, 0.65], "max_attempts": 2000}
    sampler = ScenePoseSampler(scene(toys, count=(5, 5), **box), registry)
    points = {n: registry.model_points(n)[::5] for n in toys}
    meshes = {n: trimesh.Trimesh(*registry.mesh(n).welded(), process=False) for n in toys}
    close_pairs = 0
    for index in range(8):
        placed = sampler.sample(0, index)
        assert len(placed) == 5 and len({p.name for p in placed}) == 5
        for i, a in enumerate(placed):
            for b in placed[i + 1 :]:
                ga, gb = sampler.geometries[a.name], sampler.geometries[b.name]
                if np.linalg.norm(a.t - b.t) < ga.radius + gb.radius:
                    close_pairs += 1
                # b's surface points, expressed in a's model frame, must all lie outside a
                pts = (points[b.name] @ b.R.T + b.t - a.t) @ a.R
                assert not meshes[a.name].contains(pts).any(), (index, a.name, b.name)
    assert close_pairs > 10  # the exact mesh test, not the spheres, decided these


def test_scene_that_cannot_meet_min_in_view_fails_with_the_feasible_range(registry):
    with pytest.raises(ConfigError, match=r"pose.z: \[0.01, 0.02\] is too near for 'die'.*from z >= 0\.0"):
        ScenePoseSampler(scene(["die"], z=[0.01, 0.02]), registry)
    box = {"mode": "box", "x": [1.0, 2.0], "y": [0.0, 0.0], "z": [0.2, 0.3]}
    with pytest.raises(ConfigError, match=r"pose.x/pose.y: .* keeps 'die' out of view \(at z = 0.3 m the image"):
        ScenePoseSampler(scene(["die"], **box), registry)
    with pytest.raises(ConfigError, match=r"pose.min_diameter_px: 5000.0 leaves no depth for 'die'"):
        ScenePoseSampler(scene(["die"], min_diameter_px=5000), registry)


def test_sampler_reports_exhausted_attempts(registry):
    from synthgen.scene.poses import PoseSamplingError

    cfg = scene(["die"], z=[0.3, 0.3])
    geom = object_geometry(registry, "die")
    bounds = translation_bounds(cfg.pose, cfg.camera, geom)
    with pytest.raises(PoseSamplingError, match=r"no pose of 'die' met min_in_view 0.8"):
        sample_in_view_pose(np.random.default_rng(0), geom, bounds, 0.8, accept=lambda R, t: False, max_attempts=5)
