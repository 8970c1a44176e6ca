"""Bad mesh inputs to `synthgen assets import`: a named error, or a repair with a warning.

Every bad file is generated in the test (trimesh/numpy into tmp_path). Errors are
MeshInputError (a ValueError) naming the file and the fix; the CLI turns them into one
line on stderr and exit status 2.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from synthgen.assets.importer import import_mesh
from synthgen.assets.measure import collision_proxy
from synthgen.assets.mesh import MeshFileNotFoundError, MeshInputError, load_asset_mesh, ply_bytes, save_asset_mesh
from synthgen.core.silhouette import silhouette

FEW_POINTS = 200
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def builtin_meta(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A stand-in built-in folder, so the tests never depend on assets_meta/."""
    folder = tmp_path / "builtin_meta"
    folder.mkdir()
    (folder / "die.yaml").write_text(
        "name: die\nclass_id: 1\nbuilder: die\nunits: m\ndiameter: 0.02\n"
        "bbox: {min: [-0.008, -0.008, -0.008], size: [0.016, 0.016, 0.016]}\n"
    )
    monkeypatch.setenv("SYNTHGEN_ASSETS_META", str(folder))
    return folder


def _sphere(radius: float = 0.03) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(2, radius=radius)


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    path.write_bytes(ply_bytes(np.asarray(vertices), np.asarray(faces)))
    return path


# ------------------------------------------------------------------ bad input builders


def _missing(d: Path) -> Path:
    return d / "nowhere.ply"


def _stl_suffix(d: Path) -> Path:
    path = d / "scan.stl"
    _sphere().export(path)
    return path


def _noise(suffix: str) -> Callable[[Path], Path]:
    def build(d: Path) -> Path:
        path = d / f"noise{suffix}"
        path.write_bytes(np.random.default_rng(0).bytes(3000))
        return path

    return build


def _obj_named_ply(d: Path) -> Path:
    path = d / "box.ply"
    path.write_text(_sphere().export(file_type="obj"))
    return path


def _ply_named_obj(d: Path) -> Path:
    path = d / "box.obj"
    path.write_bytes(_sphere().export(file_type="ply"))
    return path


def _stl_named_obj(d: Path) -> Path:
    path = d / "print.obj"
    path.write_bytes(_sphere().export(file_type="stl"))
    return path


def _empty_obj(d: Path) -> Path:
    path = d / "empty.obj"
    path.write_text("# nothing here\n")
    return path


def _point_cloud_ply(d: Path) -> Path:
    path = d / "cloud.ply"
    path.write_bytes(trimesh.PointCloud(_sphere().vertices).export(file_type="ply"))
    return path


def _nan_ply(d: Path) -> Path:
    sphere = _sphere()
    vertices = sphere.vertices.copy()
    vertices[5, 1] = np.nan
    return _write_ply(d / "nan.ply", vertices, sphere.faces)


def _inf_obj(d: Path) -> Path:
    sphere = _sphere()
    vertices = sphere.vertices.copy()
    vertices[7, 2] = np.inf
    path = d / "inf.obj"
    path.write_text(trimesh.Trimesh(vertices, sphere.faces, process=False).export(file_type="obj"))
    return path


def _degenerate_ply(d: Path) -> Path:
    vertices = [[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]]  # collinear: zero area
    return _write_ply(d / "sliver.ply", vertices, [[0, 1, 2], [1, 2, 3], [0, 0, 3]])


def _flat_sheet_ply(d: Path) -> Path:
    vertices = [[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0]]
    return _write_ply(d / "sheet.ply", vertices, [[0, 1, 2], [0, 2, 3]])


def _toy_40_m(d: Path) -> Path:
    path = d / "toy.ply"
    trimesh.creation.box([40.0, 20.0, 10.0]).export(path)  # 40 mm in mm, read as metres
    return path


def _die_0_01_mm(d: Path) -> Path:
    path = d / "die.ply"
    trimesh.creation.box([1e-5, 1e-5, 1e-5]).export(path)
    return path


BAD_INPUTS = [
    (_missing, {}, MeshFileNotFoundError, r"nowhere\.ply: mesh file not found"),
    (_stl_suffix, {}, MeshInputError, r"scan\.stl: unsupported mesh format '\.stl' .*convert it"),
    (_noise(".ply"), {}, MeshInputError, r"noise\.ply: not a PLY \(\.ply\) file \(it lacks the format's magic"),
    (_noise(".glb"), {}, MeshInputError, r"noise\.glb: not a binary glTF \(\.glb\) file"),
    (_noise(".obj"), {}, MeshInputError, r"noise\.obj: binary content, but \.obj is a text format"),
    (
        _obj_named_ply,
        {},
        MeshInputError,
        r"box\.ply: the content is an OBJ \(\.obj\) file, not \.ply: rename it to box\.obj",
    ),
    (
        _ply_named_obj,
        {},
        MeshInputError,
        r"box\.obj: the content is a PLY \(\.ply\) file, not \.obj: rename it to box\.ply",
    ),
    (_stl_named_obj, {}, MeshInputError, r"print\.obj: the content is an STL .* not \.obj: convert it"),
    (_empty_obj, {}, MeshInputError, r"empty\.obj: no triangles found .*export the mesh with its faces"),
    (_point_cloud_ply, {}, MeshInputError, r"cloud\.ply: no triangles found"),
    (_nan_ply, {}, MeshInputError, r"nan\.ply: 1 of 162 vertices have NaN or inf coordinates \(first: vertex 5\)"),
    (_inf_obj, {}, MeshInputError, r"inf\.obj: 1 of 162 vertices have NaN or inf coordinates \(first: vertex 7\)"),
    (_degenerate_ply, {}, MeshInputError, r"sliver\.ply: all 3 faces have zero area"),
    (_degenerate_ply, {"clean": False}, MeshInputError, r"sliver\.ply: all 3 faces have zero area"),
    (_flat_sheet_ply, {}, MeshInputError, r"sheet\.ply: the mesh encloses no volume .*import a closed mesh"),
    (_toy_40_m, {}, MeshInputError, r"toy\.ply: diameter 45\.83 m with --units m .*did you mean --units mm"),
    (_die_0_01_mm, {}, MeshInputError, r"die\.ply: diameter 1\.732e-05 m .*no --units among m, cm, mm"),
]


@pytest.mark.parametrize(
    ("build", "options", "error", "message"),
    BAD_INPUTS,
    ids=[f"{b.__name__}{'_no_clean' if o else ''}" for b, o, _, _ in BAD_INPUTS],
)
def test_a_bad_mesh_is_a_named_error_and_writes_nothing(
    tmp_path: Path, build: Callable[[Path], Path], options: dict, error: type, message: str
) -> None:
    src = build(tmp_path)
    with pytest.raises(error, match=message):
        import_mesh(src, "bad", into=tmp_path / "user", points=FEW_POINTS, **options)
    assert not (tmp_path / "user").exists()


# --------------------------------------------------------------------------- repairs


def _silhouette_of(mesh_ply: Path) -> tuple[int, float]:
    """(pixels, pixels of the disc around its x-y outline at 0.5 m) of the mesh 0.5 m in front of a camera."""
    mesh = load_asset_mesh(mesh_ply)
    vertices, faces = mesh.welded()
    closed = bool(trimesh.Trimesh(vertices, faces, process=False).is_volume)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    sil = silhouette(vertices, faces, np.eye(3), np.array([0, 0, 0.5]), K, (640, 480), closed=closed)
    radius = np.linalg.norm(vertices[:, :2], axis=1).max()  # of the outline seen along the optical axis
    return sil.px_count_all, np.pi * (600.0 * radius / 0.5) ** 2


def _warnings(caplog: pytest.LogCaptureFixture) -> str:
    return "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)


def test_a_small_hole_is_closed_with_a_warning_and_the_mesh_is_watertight(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sphere = _sphere()
    src = _write_ply(tmp_path / "holed.ply", sphere.vertices, sphere.faces[1:])
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "holed", into=tmp_path / "user", points=FEW_POINTS)
    assert "holed.ply: repaired: closed holes of up to 30 edges with 1 patch faces" in _warnings(caplog)
    mesh = load_asset_mesh(tmp_path / "user" / "holed" / "mesh.ply")
    assert trimesh.Trimesh(*mesh.welded(), process=False).is_watertight


def test_duplicate_faces_are_removed_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    sphere = _sphere()
    src = _write_ply(tmp_path / "doubled.ply", sphere.vertices, np.vstack([sphere.faces, sphere.faces[:3]]))
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "doubled", into=tmp_path / "user", points=FEW_POINTS)
    assert "doubled.ply: repaired: removed 3 duplicate or zero-area faces of 323" in _warnings(caplog)
    assert len(load_asset_mesh(tmp_path / "user" / "doubled" / "mesh.ply").faces) == len(sphere.faces)


def test_an_open_scan_is_imported_with_a_warning_and_still_collides_and_renders(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sphere = trimesh.creation.icosphere(3, radius=0.03)
    bowl = sphere.faces[sphere.triangles_center[:, 2] < 0.01]  # a hole far over 30 edges
    src = _write_ply(tmp_path / "bowl.ply", sphere.vertices, bowl)
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "bowl", into=tmp_path / "user", points=FEW_POINTS)
    text = _warnings(caplog)
    assert "bowl.ply: mesh is not watertight (" in text and "open (boundary) edges remain" in text
    assert "without back-face culling" in text
    ply = tmp_path / "user" / "bowl" / "mesh.ply"
    mesh = load_asset_mesh(ply)
    assert collision_proxy(*mesh.welded(), "bowl").manifold.volume() > 0
    pixels, disc = _silhouette_of(ply)
    assert pixels == pytest.approx(disc, rel=0.1)  # the full disc, though open on the side facing away


def test_a_non_manifold_edge_is_imported_with_a_warning_and_renders(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    box = trimesh.creation.box([0.03, 0.03, 0.03])
    other = box.copy()
    other.apply_translation([0.03, 0.03, 0.0])  # touches `box` along one edge only
    both = trimesh.util.concatenate([box, other])
    both.merge_vertices()
    src = _write_ply(tmp_path / "bowtie.ply", both.vertices, both.faces)
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "bowtie", into=tmp_path / "user", points=FEW_POINTS)
    assert "bowtie.ply: mesh is not watertight (1 non-manifold edges remain" in _warnings(caplog)
    pixels, _ = _silhouette_of(tmp_path / "user" / "bowtie" / "mesh.ply")
    assert pixels == pytest.approx(2 * (600 * 0.03 / 0.5) ** 2, rel=0.1)  # two 36 px squares, corner to corner


# -------------------------------------------------------------------------- textures


def _textured_obj(folder: Path) -> Path:
    folder.mkdir()
    sphere = _sphere()
    uv = np.random.default_rng(1).random((len(sphere.vertices), 2))
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (8, 8), (200, 20, 20)))
    trimesh.Trimesh(sphere.vertices, sphere.faces, visual=visual, process=False).export(folder / "mug.obj")
    return folder / "mug.obj"


def test_an_obj_whose_texture_is_missing_imports_without_it_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    src = _textured_obj(tmp_path / "scan")
    (src.parent / "material_0.png").unlink()
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "mug", into=tmp_path / "user", points=FEW_POINTS)
    assert "mug.obj: texture " in _warnings(caplog)
    assert "material_0.png (map_Kd in material.mtl) not found; importing without the texture" in _warnings(caplog)
    assert not (tmp_path / "user" / "mug" / "texture.png").exists()
    assert len(load_asset_mesh(tmp_path / "user" / "mug" / "mesh.ply").faces) == 320


def test_an_obj_whose_texture_is_corrupt_imports_without_it_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    src = _textured_obj(tmp_path / "scan")
    (src.parent / "material_0.png").write_bytes(b"not a png" * 20)
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "mug", into=tmp_path / "user", points=FEW_POINTS)
    assert "material_0.png (map_Kd in material.mtl) not a readable image" in _warnings(caplog)
    assert not (tmp_path / "user" / "mug" / "texture.png").exists()


def test_a_ply_whose_texture_file_is_corrupt_imports_without_it_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sphere = _sphere()
    uv = np.random.default_rng(2).random((len(sphere.vertices), 2))
    (tmp_path / "skin.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    src = tmp_path / "scan.ply"
    src.write_bytes(ply_bytes(sphere.vertices, sphere.faces, uv=uv, texture_name="skin.png"))
    with caplog.at_level(logging.WARNING):
        import_mesh(src, "scan", into=tmp_path / "user", points=FEW_POINTS)
    assert "scan.ply: texture " in _warnings(caplog) and "skin.png is not a readable image" in _warnings(caplog)
    assert not (tmp_path / "user" / "scan" / "texture.png").exists()


def test_a_stored_asset_with_a_corrupt_texture_or_truncated_ply_is_a_named_error(tmp_path: Path) -> None:
    sphere = _sphere()
    uv = np.random.default_rng(3).random((len(sphere.vertices), 2))
    texture = np.full((4, 4, 3), 90, dtype=np.uint8)
    from synthgen.assets.mesh import AssetMesh

    ply = save_asset_mesh(tmp_path / "asset", AssetMesh(sphere.vertices, sphere.faces, uv=uv, texture=texture))
    (tmp_path / "asset" / "texture.png").write_bytes(b"garbage")
    with pytest.raises(MeshInputError, match=r"mesh\.ply: texture .*texture\.png is not a readable image"):
        load_asset_mesh(ply)
    ply.write_bytes(ply.read_bytes()[:-100])
    with pytest.raises(MeshInputError, match=r"mesh\.ply: PLY data does not match its header .*truncated"):
        load_asset_mesh(ply)


# ------------------------------------------------------------------------------- CLI


@pytest.mark.parametrize(
    ("build", "named"),
    [(_noise(".ply"), "noise.ply: not a PLY"), (_nan_ply, "nan.ply: 1 of 162 vertices"), (_toy_40_m, "--units mm")],
    ids=["random_bytes", "nan_vertices", "40_m_toy"],
)
def test_cli_exits_2_naming_the_file_without_a_traceback(
    tmp_path: Path, builtin_meta: Path, build: Callable[[Path], Path], named: str
) -> None:
    src = build(tmp_path)
    env = {**os.environ, "SYNTHGEN_ASSETS_META": str(builtin_meta)}
    args = ["assets", "import", str(src), "--name", "bad", "--into", str(tmp_path / "user"), "--points", "200"]
    result = subprocess.run(
        [sys.executable, "-m", "synthgen.cli", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2, result.stderr
    assert str(src) in result.stderr and named in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "user").exists()
