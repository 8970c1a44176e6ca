"""End to end: a BOP models folder -> `import_bop_models` -> a mitsuba render -> a checked dataset.

Three BOP objects in mm (an asymmetric box, a cylinder with a continuous symmetry, a
non-manifold box that manifold3d refuses) are imported, rendered three to an image with
`collision: mesh`, and the dataset is checked: BOP ids and symmetries survive, `check_dataset`
passes, no two placed objects interpenetrate (an independent convex-hull intersection on the
dataset's own models and stored poses), and the trainer's evaluation scores the cylinder with
ADD-S and the box with ADD.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import manifold3d
import numpy as np
import pytest
import trimesh
import yaml
from test_assets_import_bop import _info

from synthgen.assets.registry import load_registry
from synthgen.dataset import bop_io
from synthgen.dataset.bop_models import import_bop_models
from synthgen.dataset.pipeline import run_render
from synthgen.dataset.shards import iter_shard
from synthgen.qa import check_dataset
from synthgen.scene.config import load_scene_config

pytestmark = pytest.mark.slow

SMOKE = Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml"
IDS = {3, 7, 9}
CYL_AXIS = [0.0, 0.0, 1.0]
CYL_OFFSET_MM = [0.0, 0.0, 2.5]
IMAGES = 3
OVERLAP_M3 = 1e-9  # 1 mm^3


def _write_models(models: Path) -> dict:
    """obj_000003 (asymmetric box), obj_000007 (cylinder), obj_000009 (box, one face flipped); mm."""
    models.mkdir(parents=True)
    box = trimesh.creation.box(extents=(24.0, 16.0, 10.0))
    vertices = box.vertices.copy()
    vertices[np.argmax(vertices.sum(axis=1))] += (4.0, 3.0, 2.0)  # pull one corner out: no symmetry left
    box = trimesh.Trimesh(vertices, box.faces, process=False)
    cyl = trimesh.creation.cylinder(radius=8.0, height=20.0, sections=24)
    cyl.apply_translation(CYL_OFFSET_MM)
    flipped = trimesh.creation.box(extents=(14.0, 14.0, 14.0))
    faces = flipped.faces.copy()
    faces[0] = faces[0][::-1]  # one face's winding flipped: non-manifold for manifold3d
    flipped = trimesh.Trimesh(flipped.vertices, faces, process=False)
    for obj_id, mesh in ((3, box), (7, cyl), (9, flipped)):
        mesh.export(models / f"obj_{obj_id:06d}.ply", encoding="binary")
    info = {
        "3": _info(box),
        "7": {**_info(cyl), "symmetries_continuous": [{"axis": CYL_AXIS, "offset": CYL_OFFSET_MM}]},
        "9": _info(flipped),
    }
    (models / "models_info.json").write_text(json.dumps(info))
    return info


def _hull(vertices_m: np.ndarray, R: np.ndarray, t: np.ndarray) -> manifold3d.Manifold:
    """Convex hull of the posed vertices (metres, camera frame) as a manifold3d solid."""
    return manifold3d.Manifold.hull_points((vertices_m @ R.T + t).astype(np.float64))


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """(dataset folder, import folder, source models_info) of a 3-image render of the three BOP objects."""
    root = tmp_path_factory.mktemp("bop_render")
    source = _write_models(root / "bopt" / "models")
    into = root / "assets_bopt"
    import_bop_models(root / "bopt" / "models", into, prefix="bopt", points=200)
    scene = yaml.safe_load(SMOKE.read_text())
    scene["objects"].update(classes=["bopt_3", "bopt_7", "bopt_9"], count=[3, 3], asset_dirs=[str(into)])
    scene["pose"].update(collision="mesh", z=[0.08, 0.1])  # near: crowded images, so the exact test decides
    scene["render"]["renderer"] = "mitsuba"
    scene["output"].update(images=IMAGES, shard_size=3)
    path = root / "bop_scene.yaml"
    path.write_text(yaml.safe_dump(scene))
    out = root / "data"
    run_render(load_scene_config(path), out, workers=1, progress=False)
    return out, into, source


def _instances(out: Path) -> list[list[dict]]:
    """gt.json of every sample, in shard order."""
    samples = []
    for shard in sorted(out.rglob("shard-*.tar")):
        samples += [json.loads(fields["gt.json"]) for _, fields in iter_shard(shard)]
    return samples


def test_the_non_manifold_box_really_is_non_manifold_after_import(rendered) -> None:
    _, into, _ = rendered
    mesh = load_registry([into]).mesh("bopt_9")
    raw = manifold3d.Mesh(vert_properties=mesh.vertices.astype(np.float32), tri_verts=mesh.faces.astype(np.uint32))
    with pytest.raises(manifold3d.ManifoldError):
        manifold3d.Manifold(raw)


def test_render_keeps_bop_ids_and_symmetries(rendered) -> None:
    out, _, source = rendered
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["state"] == "complete" and manifest["images"] == IMAGES
    samples = _instances(out)
    assert len(samples) == IMAGES
    assert all(len(gt) == 3 for gt in samples), [len(gt) for gt in samples]
    assert {g["obj_id"] for gt in samples for g in gt} <= IDS
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert {int(k) for k in info} == IDS
    cont = info["7"]["symmetries_continuous"]
    assert len(cont) == 1 and cont[0]["axis"] == CYL_AXIS
    assert cont[0]["offset"] == pytest.approx(CYL_OFFSET_MM, abs=1e-6)
    assert not info["7"].get("symmetries_discrete")
    for asym in ("3", "9"):
        assert not info[asym].get("symmetries_continuous") and not info[asym].get("symmetries_discrete"), asym
        assert info[asym]["diameter"] == pytest.approx(source[asym]["diameter"], rel=1e-6)


def test_check_dataset_passes(rendered) -> None:
    out, _, _ = rendered
    report = check_dataset(out)
    assert report.ok, [f"{f.check}: {f.message}" for f in report.failures]


def test_no_two_objects_interpenetrate(rendered) -> None:
    out, _, _ = rendered
    meshes = {
        obj_id: trimesh.load(out / "models" / f"obj_{obj_id:06d}.ply", process=False).vertices / bop_io.MM_PER_M
        for obj_id in IDS
    }
    near = 0
    for gt in _instances(out):
        posed = []
        for g in gt:
            R, t = bop_io.pose_from_bop(g["cam_R_m2c"], g["cam_t_m2c"])
            posed.append((g["obj_id"], t, _hull(meshes[g["obj_id"]], R, t)))
        for (ia, ta, a), (ib, tb, b) in itertools.combinations(posed, 2):
            assert a.volume() > 1e-7 and b.volume() > 1e-7  # real solids (the hulls are at least 1000 mm^3)
            overlap = (a ^ b).volume()
            assert overlap < OVERLAP_M3, f"obj {ia} and obj {ib} interpenetrate by {overlap * 1e9:.3f} mm^3"
            ra, rb = (np.linalg.norm(meshes[i], axis=1).max() for i in (ia, ib))
            near += int(np.linalg.norm(ta - tb) < ra + rb)
    # The oracle itself can fail: two hulls on top of each other overlap.
    v = meshes[9]
    eye = np.eye(3)
    assert (_hull(v, eye, np.zeros(3)) ^ _hull(v, eye, np.array([0.005, 0, 0]))).volume() > OVERLAP_M3
    assert near > 0, "no pair had meeting bounding spheres: the exact mesh test was never exercised"


def test_trainer_scores_the_cylinder_with_adds_and_the_box_with_add(rendered) -> None:
    from train.data.objects import load_object_set
    from train.evaluation import metrics
    from train.evaluation.evaluate import instance_records

    out, _, _ = rendered
    objects = load_object_set(out / "models", n_points=500)
    assert objects.obj_ids == sorted(IDS)
    by_id = {c.obj_id: c for c in objects.classes}
    assert by_id[7].symmetric and len(by_id[7].symmetries) > 0
    assert not by_id[3].symmetric and not by_id[9].symmetric
    # Ground truth and an estimate off by a quarter turn about the cylinder's axis (through its offset).
    R_gt, t_gt = np.eye(3), np.array([0.0, 0.0, 0.3])
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    offset = np.asarray(CYL_OFFSET_MM) / bop_io.MM_PER_M
    estimate = (Rz, t_gt + offset - Rz @ offset)
    K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
    records = instance_records(objects, K, [7, 3], [(R_gt, t_gt)] * 2, [estimate] * 2)
    cyl, box = records
    assert cyl["symmetric"] and cyl["adds_m"] is not None and box["adds_m"] is None and not box["symmetric"]
    threshold = {r["class_name"]: metrics.ADD_FRACTION * r["diameter"] for r in records}
    # The turn is wrong by ADD for both, right by ADD-S for the cylinder: the choice decides the score.
    assert cyl["add_m"] > threshold[cyl["class_name"]] > cyl["adds_m"]
    assert box["add_m"] > threshold[box["class_name"]]
    rows = {row["class_name"]: row for row in metrics.build_report(records)["per_class"]}
    assert rows[cyl["class_name"]]["add_s_10pct"] == 100.0  # ADD-S chosen
    assert rows[box["class_name"]]["add_s_10pct"] == 0.0  # ADD chosen
