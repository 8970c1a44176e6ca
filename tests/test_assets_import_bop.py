"""`synthgen assets import-bop`: a BOP models folder's objects as classes with BOP's ids."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial.distance import pdist

from synthgen.assets.registry import AssetRegistry, load_registry, parse_metadata
from synthgen.cli import main
from synthgen.dataset.bop_io import symmetries_to_bop
from synthgen.dataset.bop_models import import_bop_models
from synthgen.scene.config import ConfigError, load_scene_config
from train.data.objects import dataset_class_names, load_object_set

FEW_POINTS = 200
BOX_CENTRE_MM = np.array([5.0, 0.0, 0.0])
CYL_CENTRE_MM = np.array([0.0, 0.0, 3.0])


def _rot_z_180_about(centre_mm: np.ndarray) -> list[float]:
    """Flattened 4x4 (translation in mm) of a half turn about z through `centre_mm`."""
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    T[:3, 3] = centre_mm - T[:3, :3] @ centre_mm
    return [float(x) for x in T.reshape(-1)]


def _info(mesh: trimesh.Trimesh) -> dict:
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    entry = {"diameter": float(pdist(mesh.vertices).max())}
    for axis, a, s in zip("xyz", lo, hi - lo, strict=True):
        entry[f"min_{axis}"], entry[f"size_{axis}"] = float(a), float(s)
    return entry


@pytest.fixture
def bop_models(tmp_path: Path) -> Path:
    """tmp/lmo/models: obj_000001.ply (a box, discrete symmetry), obj_000005.ply (a cylinder,
    continuous symmetry), both in mm and off-centre, and models_info.json."""
    models = tmp_path / "LMO" / "models"
    models.mkdir(parents=True)
    box = trimesh.creation.box(extents=(40.0, 30.0, 20.0))
    box.apply_translation(BOX_CENTRE_MM)
    cyl = trimesh.creation.cylinder(radius=15.0, height=40.0, sections=24)
    cyl.apply_translation(CYL_CENTRE_MM)
    box.export(models / "obj_000001.ply", encoding="binary")
    cyl.export(models / "obj_000005.ply", encoding="ascii")
    info = {
        "1": {**_info(box), "symmetries_discrete": [_rot_z_180_about(BOX_CENTRE_MM)]},
        "5": {**_info(cyl), "symmetries_continuous": [{"axis": [0.0, 0.0, 1.0], "offset": CYL_CENTRE_MM.tolist()}]},
    }
    (models / "models_info.json").write_text(json.dumps(info))
    return models


def test_bop_objects_keep_their_ids_units_and_symmetries(bop_models: Path, tmp_path: Path) -> None:
    into = tmp_path / "assets_lmo"
    metas = import_bop_models(bop_models, into, points=FEW_POINTS)
    source = json.loads((bop_models / "models_info.json").read_text())
    infos = {parse_metadata(m).class_id: parse_metadata(m) for m in metas}
    assert sorted(infos) == [1, 5]
    assert [infos[i].name for i in (1, 5)] == ["lmo_1", "lmo_5"]
    for obj_id, info in infos.items():
        entry = source[str(obj_id)]
        assert info.units == "mm"
        assert info.diameter == pytest.approx(entry["diameter"] / 1000, rel=1e-6)
        assert info.bbox_min == pytest.approx([entry[f"min_{a}"] / 1000 for a in "xyz"], rel=1e-6)
        back = symmetries_to_bop(info)
        want = np.asarray(entry.get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 16)
        np.testing.assert_allclose(np.asarray(back["symmetries_discrete"]).reshape(-1, 16), want, atol=1e-9)
        assert len(back["symmetries_continuous"]) == len(entry.get("symmetries_continuous", []))
        for ours, theirs in zip(back["symmetries_continuous"], entry.get("symmetries_continuous", []), strict=True):
            assert ours["axis"] == pytest.approx(theirs["axis"]) and ours["offset"] == pytest.approx(theirs["offset"])
    assert infos[1].symmetries_discrete[0][3] == pytest.approx(0.010)  # the translation, in metres
    assert infos[5].symmetries_continuous[0][1] == pytest.approx((0.0, 0.0, 0.003))
    # the model frame is BOP's (no recentring): the mesh still sits off-centre, in metres
    registry = load_registry([into])
    assert registry.mesh("lmo_1").vertices.min(axis=0) == pytest.approx((BOX_CENTRE_MM - [20, 15, 10]) / 1000)


def test_prefix_and_cli(bop_models: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    into = tmp_path / "mine"
    assert main(["assets", "import-bop", str(bop_models), "--into", str(into), "--prefix", "My-Set"]) == 0
    assert sorted(p.name for p in into.glob("*.yaml")) == ["my_set_1.yaml", "my_set_5.yaml"]
    assert "2 BOP classes" in capsys.readouterr().out
    assert main(["assets", "import-bop", str(bop_models), "--into", str(into), "--prefix", "My-Set"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_a_mesh_without_models_info_entry_is_refused_before_anything_is_written(
    bop_models: Path, tmp_path: Path
) -> None:
    info = json.loads((bop_models / "models_info.json").read_text())
    del info["5"]
    (bop_models / "models_info.json").write_text(json.dumps(info))
    into = tmp_path / "assets_lmo"
    with pytest.raises(ValueError, match=r"models_info\.json: no entry '5' for obj_000005\.ply"):
        import_bop_models(bop_models, into, points=FEW_POINTS)
    assert not into.exists()


def test_registry_keeps_shared_ids_apart_by_name_and_a_scene_refuses_them(bop_models: Path, tmp_path: Path) -> None:
    into = tmp_path / "assets_lmo"
    import_bop_models(bop_models, into, points=FEW_POINTS)
    registry = load_registry([into])
    assert registry.get("die").class_id == registry.get("lmo_1").class_id == 1
    assert registry.get("lmo_1").meta_path.parent == into
    registry.check_unique_ids(["die", "lmo_5"], "x.yaml")  # distinct ids: fine

    scene = {
        "camera": {"width": 160, "height": 120, "K": [[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]]},
        "objects": {"classes": ["lmo_5"], "count": [1, 2], "asset_dirs": [str(into)]},
    }
    ok = tmp_path / "ok.yaml"
    ok.write_text(yaml.safe_dump(scene))
    assert load_scene_config(ok).objects.classes == ("lmo_5",)
    scene["objects"]["classes"] = ["die", "lmo_1"]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(scene))
    with pytest.raises(ConfigError, match=r"bad\.yaml: objects\.classes: 'die' .* and 'lmo_1' .* share class_id 1"):
        load_scene_config(bad)


def test_check_unique_ids_names_both_classes(tmp_path: Path) -> None:
    def meta(name: str, cid: int) -> Path:
        path = tmp_path / f"{name}.yaml"
        path.write_text(
            f"name: {name}\nclass_id: {cid}\nbuilder: die\ndiameter: 0.02\nbbox: {{min: [0, 0, 0], size: [1, 1, 1]}}\n"
        )
        return path

    registry = AssetRegistry([parse_metadata(meta("a", 3)), parse_metadata(meta("b", 3)), parse_metadata(meta("c", 4))])
    assert registry.names() == ["a", "b", "c"]
    registry.check_unique_ids(("a", "c"), "s.yaml")
    with pytest.raises(ValueError, match=r"s\.yaml: objects\.classes: 'a' \(.*a\.yaml\) and 'b' \(.*b\.yaml\) share"):
        registry.check_unique_ids(("a", "c", "b"), "s.yaml")


def test_trainer_names_classes_from_the_dataset_not_the_registry(bop_models: Path, tmp_path: Path) -> None:
    dataset = bop_models.parent
    # no dataset.json: obj_XXXXXX, even though the built-in 'die' has class_id 1 on this machine
    objects = load_object_set(bop_models, n_points=50)
    assert objects.names == ["obj_000001", "obj_000005"]
    # the dataset's own names with ids
    (dataset / "dataset.json").write_text(json.dumps({"classes": [{"name": "ape", "obj_id": 1}, "obj_000005"]}))
    objects = load_object_set(bop_models, n_points=50)
    assert objects.names == ["ape", "obj_000005"]
    assert dataset_class_names(dataset, [1, 5]) == {1: "ape", 5: "obj_000005"}
    # an explicit mapping wins
    assert load_object_set(bop_models, [5], n_points=50, class_names={5: "can"}).names == ["can"]
    # plain names (what `synthgen render` writes): one name and one model pair up
    (dataset / "dataset.json").write_text(json.dumps({"classes": ["lmo_5"]}))
    assert dataset_class_names(dataset, [5]) == {5: "lmo_5"}
    # several plain names: paired by name through the render's own asset_dirs
    config = {"objects": {"asset_dirs": [str(tmp_path / "assets_lmo")]}}
    (dataset / "dataset.json").write_text(json.dumps({"classes": ["lmo_5", "lmo_1"], "config": config}))
    assert load_object_set(bop_models, n_points=50).names == ["obj_000001", "obj_000005"]  # not imported yet
    import_bop_models(bop_models, tmp_path / "assets_lmo", points=FEW_POINTS)
    assert load_object_set(bop_models, n_points=50).names == ["lmo_1", "lmo_5"]
    # plain names that cannot be paired are not guessed
    (dataset / "dataset.json").write_text(json.dumps({"classes": ["nope_a", "nope_b"]}))
    assert load_object_set(bop_models, n_points=50).names == ["obj_000001", "obj_000005"]
