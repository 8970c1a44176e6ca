"""Tests for the procedural animal figurines (synthgen.assets.animals)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from synthgen.assets.animals import ANIMAL_NAMES, BUILDER_VERSION, DISPLAY_NAMES, build_animal
from synthgen.assets.mesh import AssetMesh, load_asset_mesh, save_asset_mesh

_CACHE: dict[str, AssetMesh] = {}


def _animal(name: str) -> AssetMesh:
    """Build each animal once per test session (a build takes a fraction of a second)."""
    if name not in _CACHE:
        _CACHE[name] = build_animal(name)
    return _CACHE[name]


def _height(name: str) -> float:
    return float(np.ptp(_animal(name).vertices[:, 2]))


def _brightness(name: str) -> np.ndarray:
    return _animal(name).vertex_colors.astype(np.float64).mean(axis=1)


def test_names_have_display_names_and_version_is_int():
    assert len(ANIMAL_NAMES) == 12 and len(set(ANIMAL_NAMES)) == 12
    assert set(DISPLAY_NAMES) == set(ANIMAL_NAMES)
    assert DISPLAY_NAMES["giraffe_parent"] == "Parent giraffe"
    assert DISPLAY_NAMES["rhino_child"] == "Child rhino"
    assert isinstance(BUILDER_VERSION, int)


@pytest.mark.parametrize("name", ANIMAL_NAMES)
def test_animal_is_a_single_watertight_outward_facing_solid(name):
    v, f = _animal(name).welded()
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.volume > 0


@pytest.mark.parametrize("name", ANIMAL_NAMES)
def test_animal_is_centred_on_its_bounding_box(name):
    v = _animal(name).vertices
    centre = (v.min(axis=0) + v.max(axis=0)) / 2.0
    assert np.all(np.abs(centre) < 1e-9)


@pytest.mark.parametrize("name", ANIMAL_NAMES)
def test_animal_height_is_figurine_sized(name):
    lo, hi = (0.07, 0.125) if name.endswith("_parent") else (0.045, 0.075)
    assert lo <= _height(name) <= hi


@pytest.mark.parametrize("species", sorted({n.split("_")[0] for n in ANIMAL_NAMES}))
def test_parent_is_taller_than_child(species):
    assert _height(f"{species}_parent") > _height(f"{species}_child") + 0.01


@pytest.mark.parametrize("name", ANIMAL_NAMES)
def test_animal_stands_upright_facing_plus_x(name):
    # Longer along x (facing direction) than wide along y; giraffe taller than long.
    ext = np.ptp(_animal(name).vertices, axis=0)
    assert ext[0] > ext[1]
    # Soles flat on the bottom plane: several vertices (four feet) lie on the lowest z.
    z = _animal(name).vertices[:, 2]
    assert np.count_nonzero(z < z.min() + 1e-6) >= 8


@pytest.mark.parametrize("name", ANIMAL_NAMES)
def test_face_count_is_moderate_and_edges_are_fine(name):
    mesh = _animal(name)
    assert 3_000 <= len(mesh.faces) <= 30_000
    edges = np.linalg.norm(mesh.vertices[mesh.faces[:, [1, 2, 0]]] - mesh.vertices[mesh.faces], axis=2)
    assert np.median(edges) < 0.0025  # metres: fine enough for stripes to show


@pytest.mark.parametrize("name", ANIMAL_NAMES)
def test_animal_has_varied_vertex_colours_and_dark_eyes(name):
    mesh = _animal(name)
    assert mesh.vertex_colors is not None and mesh.vertex_colors.dtype == np.uint8
    assert len(np.unique(mesh.vertex_colors, axis=0)) > 10
    assert np.count_nonzero(_brightness(name) < 40) >= 5  # the eyes at least


@pytest.mark.parametrize("name", ["zebra_parent", "zebra_child"])
def test_zebra_is_black_and_white_striped(name):
    b = _brightness(name)
    assert np.mean(b < 60) > 0.1
    assert np.mean(b > 180) > 0.1


@pytest.mark.parametrize("name", ["tiger_parent", "tiger_child"])
def test_tiger_is_orange_with_black_stripes_and_a_white_belly(name):
    c = _animal(name).vertex_colors.astype(np.int64)
    b = c.mean(axis=1)
    orange = (c[:, 0] > 180) & (c[:, 0] > c[:, 1] + 50) & (c[:, 1] > c[:, 2] + 40)
    white = c.min(axis=1) > 200
    assert np.mean(b < 60) > 0.1
    assert np.mean(orange) > 0.25
    assert np.mean(white) > 0.03


@pytest.mark.parametrize("name", ["giraffe_parent", "giraffe_child"])
def test_giraffe_has_brown_patches_on_tan(name):
    c = _animal(name).vertex_colors.astype(np.int64)
    brown = (c[:, 0] < 165) & (c[:, 0] > c[:, 2] + 40)
    tan = (c[:, 0] > 205) & (c[:, 1] > 160) & (c[:, 0] > c[:, 2] + 50)
    assert np.mean(brown) > 0.15
    assert np.mean(tan) > 0.15


def test_lion_parent_has_a_dark_mane_and_the_child_does_not():
    def dark_brown(name: str) -> float:
        c = _animal(name).vertex_colors.astype(np.int64)
        return float(np.mean((c[:, 0] < 140) & (c[:, 0] > c[:, 2] + 40)))

    assert dark_brown("lion_parent") > 0.1
    assert dark_brown("lion_child") < 0.05


@pytest.mark.parametrize("name", ["elephant_parent", "elephant_child", "rhino_parent", "rhino_child"])
def test_elephant_and_rhino_are_mostly_grey(name):
    c = _animal(name).vertex_colors.astype(np.float64)
    saturation = (c.max(axis=1) - c.min(axis=1)) / np.maximum(c.max(axis=1), 1.0)
    assert np.mean(saturation < 0.2) > 0.8


@pytest.mark.parametrize("name", ["zebra_child", "elephant_parent"])
def test_build_is_deterministic(name):
    a, b = build_animal(name), _animal(name)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.vertex_colors, b.vertex_colors)


@pytest.mark.parametrize("name", ["giraffe_parent", "rhino_child"])
def test_animal_stays_watertight_through_a_ply_round_trip(name, tmp_path):
    # The registry caches built meshes as float32 PLY; welding must not merge distinct vertices.
    mesh = _animal(name)
    loaded = load_asset_mesh(save_asset_mesh(tmp_path, mesh))
    v, f = loaded.welded()
    assert len(v) == len(mesh.vertices)
    assert trimesh.Trimesh(v, f, process=False).is_watertight
    assert np.array_equal(loaded.vertex_colors, mesh.vertex_colors)


def test_unknown_animal_raises_value_error_naming_it():
    with pytest.raises(ValueError, match=r"unknown animal 'unicorn_parent' \(expected one of giraffe_parent, "):
        build_animal("unicorn_parent")
