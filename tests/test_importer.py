"""Tests for synthgen.assets.importer and its readers (synthgen.assets.exchange): every format
round-trips, errors name the fix.

All inputs are tiny meshes generated into tmp_path; nothing is downloaded or checked in.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from synthgen.assets.exchange.formats import SUPPORTED_SUFFIXES
from synthgen.assets.exchange.load import read_mesh_file
from synthgen.assets.importer import import_mesh
from synthgen.assets.mesh import AssetMesh, load_asset_mesh, save_asset_mesh
from synthgen.assets.registry import load_registry, parse_metadata

FEW_POINTS = 200  # model points for tests that are not about model points (speed)


# ---------------------------------------------------------------------------- helpers


@pytest.fixture(autouse=True)
def builtin_meta(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A stand-in built-in folder holding one class ('die', id 1), so tests never depend on
    what assets_meta/ holds right now."""
    folder = tmp_path / "builtin_meta"
    folder.mkdir()
    (folder / "die.yaml").write_text(
        "name: die\nclass_id: 1\nbuilder: die\nunits: m\ndiameter: 0.02\n"
        "bbox: {min: [-0.008, -0.008, -0.008], size: [0.016, 0.016, 0.016]}\n"
    )
    monkeypatch.setenv("SYNTHGEN_ASSETS_META", str(folder))
    return folder


def _ellipsoid(subdivisions: int = 2) -> trimesh.Trimesh:
    """A ~10 cm ellipsoid, off the origin and tilted: nothing about it is symmetric to the axes."""
    sphere = trimesh.creation.icosphere(subdivisions)
    rot = Rotation.from_euler("xyz", [20, 35, 50], degrees=True).as_matrix()
    vertices = (sphere.vertices * [0.03, 0.05, 0.02]) @ rot.T + [0.1, -0.2, 0.3]
    return trimesh.Trimesh(vertices, sphere.faces, process=False)


def _texture(seed: int = 0, size: int = 8) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


def _uv_for(vertices: np.ndarray) -> np.ndarray:
    """Smooth UVs in (0.05, 0.95) from positions (no seams)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return 0.05 + 0.9 * (vertices[:, :2] - lo[:2]) / (hi - lo)[:2]


def _srgb_from_linear_u8(values: np.ndarray) -> np.ndarray:
    c = np.asarray(values, dtype=np.float64)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def _centre(vertices: np.ndarray) -> np.ndarray:
    return (vertices.min(axis=0) + vertices.max(axis=0)) / 2


def _assert_same_vertex_set(got: np.ndarray, expected: np.ndarray, rel: float = 1e-6) -> np.ndarray:
    """Nearest-neighbour match both ways, max distance / diameter < rel; returns got -> expected index."""
    diameter = pdist(expected).max()
    d_ge, idx = cKDTree(expected).query(got)
    d_eg, _ = cKDTree(got).query(expected)
    assert max(d_ge.max(), d_eg.max()) / diameter < rel, (d_ge.max(), d_eg.max(), diameter)
    return idx


def _imported(meta_path: Path) -> AssetMesh:
    info = parse_metadata(meta_path)
    return load_asset_mesh(info.mesh_path)


def _textured_obj(folder: Path, mesh: trimesh.Trimesh, texture: np.ndarray) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    visual = trimesh.visual.TextureVisuals(uv=_uv_for(mesh.vertices), image=Image.fromarray(texture))
    path = folder / "scan.obj"
    trimesh.Trimesh(mesh.vertices, mesh.faces, visual=visual, process=False).export(path)
    return path


def _pbr_textured(mesh: trimesh.Trimesh, texture: np.ndarray) -> trimesh.Trimesh:
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(texture), baseColorFactor=[255, 255, 255, 255]
    )
    visual = trimesh.visual.TextureVisuals(uv=_uv_for(mesh.vertices), material=material)
    return trimesh.Trimesh(mesh.vertices, mesh.faces, visual=visual, process=False)


def _vertex_colours(n: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 3), dtype=np.uint8)


# USD: a hexagonal prism in cm (hexagon caps + quad sides: polygons to fan-triangulate)
HEX_RADIUS_CM, HEX_HEIGHT_CM = 3.0, 4.0


def _hex_prism() -> tuple[np.ndarray, list[int], list[int]]:
    ang = np.arange(6) * np.pi / 3
    ring = np.stack([HEX_RADIUS_CM * np.cos(ang), HEX_RADIUS_CM * np.sin(ang)], axis=1)
    points = np.concatenate([np.c_[ring, np.zeros(6)], np.c_[ring, np.full(6, HEX_HEIGHT_CM)]])
    counts, indices = [6, 6], [5, 4, 3, 2, 1, 0, 6, 7, 8, 9, 10, 11]
    for i in range(6):
        j = (i + 1) % 6
        counts.append(4)
        indices += [i, j, 6 + j, 6 + i]
    return points, counts, indices


XFORM_T, XFORM_R_DEG = (1.0, 2.0, 3.0), (10.0, 20.0, 30.0)


def _hex_world(points: np.ndarray, scale: tuple[float, float, float]) -> np.ndarray:
    """What translate * rotateXYZ * scale (USD op order) does to `points`, independently of pxr."""
    rot = Rotation.from_euler("xyz", XFORM_R_DEG, degrees=True).as_matrix()
    return (points * scale) @ rot.T + XFORM_T


def _author_usd(
    path: Path,
    meters_per_unit: float | None = 0.01,
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0),
    display_color: tuple[np.ndarray, str] | None = None,
    texture_file: str | None = None,
) -> tuple[np.ndarray, list[int], list[int]]:
    """Author the hex prism under a transformed Xform; optional displayColor or texture."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    points, counts, indices = _hex_prism()
    stage = Usd.Stage.CreateNew(str(path))
    if meters_per_unit is not None:
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    root = UsdGeom.Xform.Define(stage, "/root")
    stage.SetDefaultPrim(root.GetPrim())
    xf = UsdGeom.Xform.Define(stage, "/root/obj")
    xf.AddTranslateOp().Set(Gf.Vec3d(*XFORM_T))
    xf.AddRotateXYZOp().Set(Gf.Vec3f(*XFORM_R_DEG))
    xf.AddScaleOp().Set(Gf.Vec3f(*scale))
    mesh = UsdGeom.Mesh.Define(stage, "/root/obj/prism")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    mesh.CreateSubdivisionSchemeAttr("none")
    if display_color is not None:
        values, interpolation = display_color
        pv = mesh.CreateDisplayColorPrimvar(interpolation)
        pv.Set(Vt.Vec3fArray.FromNumpy(values.astype(np.float32)))
    if texture_file is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
        )
        st.Set(Vt.Vec2fArray.FromNumpy(_hex_st(points, indices).astype(np.float32)))
        material = UsdShade.Material.Define(stage, "/root/mat")
        surface = UsdShade.Shader.Define(stage, "/root/mat/surface")
        surface.CreateIdAttr("UsdPreviewSurface")
        reader = UsdShade.Shader.Define(stage, "/root/mat/st_reader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
        tex = UsdShade.Shader.Define(stage, "/root/mat/diffuse_tex")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture_file)
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
        material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return points, counts, indices


def _hex_st(points: np.ndarray, indices: list[int]) -> np.ndarray:
    """Face-varying UVs: caps and sides in separate texture regions, so vertices split at seams."""
    st = []
    corners = np.asarray(indices)
    for k, p in enumerate(corners):
        x, y, z = points[p]
        if k < 12:  # caps
            st.append([0.25 + 0.04 * x + (0.5 if k >= 6 else 0.0), 0.75 + 0.04 * y])
        else:  # sides: u around, v up
            side = (k - 12) // 4
            corner = (k - 12) % 4
            st.append([(side + (corner in (1, 2))) / 6.0, 0.1 + 0.1 * z])
    return np.asarray(st)


# ------------------------------------------------------------------------ each format


def test_obj_with_mtl_texture_round_trips_geometry_and_texture(tmp_path: Path) -> None:
    mesh, texture = _ellipsoid(), _texture()
    src = _textured_obj(tmp_path / "src", mesh, texture)
    meta = import_mesh(src, "obj_scan", into=tmp_path / "user", clean=False, points=FEW_POINTS)
    got = _imported(meta)
    _assert_same_vertex_set(got.vertices, mesh.vertices - _centre(mesh.vertices))
    assert got.texture is not None and np.array_equal(got.texture, texture)
    assert got.uv is not None and len(got.faces) == len(mesh.faces)


def test_obj_with_vertex_colours_keeps_them(tmp_path: Path) -> None:
    mesh = _ellipsoid()
    colours = _vertex_colours(len(mesh.vertices))
    src = tmp_path / "colours.obj"
    trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False).export(src)
    got = _imported(import_mesh(src, "obj_colours", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    idx = _assert_same_vertex_set(got.vertices, mesh.vertices - _centre(mesh.vertices))
    assert np.array_equal(got.vertex_colors, colours[idx])


def test_obj_material_kd_colours_become_vertex_colours(tmp_path: Path) -> None:
    mesh = _ellipsoid(1)
    half = len(mesh.faces) // 2
    lines = ["mtllib two.mtl"] + [f"v {x:.10f} {y:.10f} {z:.10f}" for x, y, z in mesh.vertices]
    lines += ["usemtl red"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces[:half]]
    lines += ["usemtl blue"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces[half:]]
    (tmp_path / "two.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "two.mtl").write_text("newmtl red\nKd 1.0 0.0 0.0\nnewmtl blue\nKd 0.0 0.0 1.0\n")
    got = read_mesh_file(tmp_path / "two.obj")
    assert got.texture is None and got.vertex_colors is not None
    assert len(got.faces) == len(mesh.faces)
    assert {tuple(c) for c in got.vertex_colors} == {(255, 0, 0), (0, 0, 255)}


def test_obj_uv_seams_are_kept_through_loading_and_cleaning(tmp_path: Path) -> None:
    box = trimesh.creation.box([0.04, 0.03, 0.02])
    corners_v = box.faces.reshape(-1)
    corner_uv = np.stack([(np.arange(36) + 0.5) / 36, 0.2 + 0.3 * (np.arange(36) % 3)], axis=1)
    lines = ["mtllib seams.mtl", "usemtl tex"] + [f"v {x:.10f} {y:.10f} {z:.10f}" for x, y, z in box.vertices]
    lines += [f"vt {u:.10f} {v:.10f}" for u, v in corner_uv]
    lines += [f"f {a + 1}/{3 * k + 1} {b + 1}/{3 * k + 2} {c + 1}/{3 * k + 3}" for k, (a, b, c) in enumerate(box.faces)]
    (tmp_path / "seams.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "seams.mtl").write_text("newmtl tex\nKd 1 1 1\nmap_Kd seams.png\n")
    Image.fromarray(_texture(12)).save(tmp_path / "seams.png")
    got = _imported(import_mesh(tmp_path / "seams.obj", "seams", into=tmp_path / "user", points=FEW_POINTS))
    assert len(got.vertices) == 36 and len(got.faces) == 12  # one vertex per (position, uv) pair
    assert len(np.unique(np.round(got.vertices, 9), axis=0)) == 8
    authored = np.c_[box.vertices[corners_v] / 0.05, corner_uv]
    d, _ = cKDTree(authored).query(np.c_[got.vertices / 0.05, got.uv])
    assert d.max() < 1e-6
    assert trimesh.Trimesh(*got.welded(), process=False).is_watertight


def test_ply_with_vertex_colours_round_trips(tmp_path: Path) -> None:
    mesh = _ellipsoid()
    colours = _vertex_colours(len(mesh.vertices), seed=2)
    src = tmp_path / "scan.ply"
    trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False).export(src)
    got = _imported(import_mesh(src, "ply_scan", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    idx = _assert_same_vertex_set(got.vertices, mesh.vertices - _centre(mesh.vertices))
    assert np.array_equal(got.vertex_colors, colours[idx])
    assert len(got.faces) == len(mesh.faces)


def test_ply_with_uv_and_texture_file_keeps_the_texture(tmp_path: Path) -> None:
    mesh, texture = _ellipsoid(), _texture(3)
    uv = _uv_for(mesh.vertices)
    ply = save_asset_mesh(tmp_path / "src", AssetMesh(mesh.vertices, mesh.faces, uv=uv, texture=texture))
    got = _imported(import_mesh(ply, "ply_textured", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    idx = _assert_same_vertex_set(got.vertices, mesh.vertices - _centre(mesh.vertices))
    assert np.array_equal(got.texture, texture)
    assert np.abs(got.uv - uv[idx]).max() < 1e-6


def test_ascii_ply_with_quads_and_face_colours(tmp_path: Path) -> None:
    box = trimesh.creation.box([0.04, 0.03, 0.02])
    v = box.vertices + np.array([0.5, 0.5, 0.5])
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    lines = ["ply", "format ascii 1.0", "element vertex 8", "property float x", "property float y"]
    lines += ["property float z", "element face 6", "property list uchar int vertex_indices"]
    lines += ["property uchar red", "property uchar green", "property uchar blue", "end_header"]
    lines += [f"{x} {y} {z}" for x, y, z in v] + [f"4 {' '.join(map(str, q))} 10 200 30" for q in quads]
    (tmp_path / "quads.ply").write_text("\n".join(lines) + "\n")
    got = read_mesh_file(tmp_path / "quads.ply")
    assert len(got.faces) == 12
    _assert_same_vertex_set(got.vertices, v)
    assert np.all(got.vertex_colors == [10, 200, 30])


def test_glb_with_base_colour_texture_round_trips(tmp_path: Path) -> None:
    mesh, texture = _ellipsoid(), _texture(4)
    src = tmp_path / "scan.glb"
    _pbr_textured(mesh, texture).export(src)
    got = _imported(import_mesh(src, "glb_scan", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    _assert_same_vertex_set(got.vertices, mesh.vertices - _centre(mesh.vertices))
    assert np.array_equal(got.texture, texture)


def test_glb_vertex_colours_are_read_as_linear_and_stored_as_srgb(tmp_path: Path) -> None:
    mesh = _ellipsoid()
    colours = _vertex_colours(len(mesh.vertices), seed=5)
    src = tmp_path / "colours.glb"
    trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False).export(src)
    got = read_mesh_file(src)
    idx = _assert_same_vertex_set(got.vertices, mesh.vertices)
    expected = _srgb_from_linear_u8(colours / 255.0)
    assert np.abs(got.vertex_colors.astype(int) - expected[idx].astype(int)).max() <= 1


def test_glb_base_colour_factor_becomes_constant_vertex_colour(tmp_path: Path) -> None:
    mesh = _ellipsoid(1)
    material = trimesh.visual.material.PBRMaterial(baseColorFactor=[0.8, 0.2, 0.05, 1.0])
    src = tmp_path / "plain.glb"
    trimesh.Trimesh(mesh.vertices, mesh.faces, visual=trimesh.visual.TextureVisuals(material=material)).export(src)
    got = read_mesh_file(src)
    assert got.texture is None
    factor_u8 = np.round(np.array([0.8, 0.2, 0.05]) * 255) / 255  # glTF stores it, trimesh reads it as uint8
    assert np.abs(got.vertex_colors.astype(int) - _srgb_from_linear_u8(factor_u8).astype(int)).max() <= 1


def test_gltf_with_external_buffers_and_texture_round_trips(tmp_path: Path) -> None:
    mesh, texture = _ellipsoid(), _texture(6)
    folder = tmp_path / "gltf"
    folder.mkdir()
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(_pbr_textured(mesh, texture)))
    for name, data in files.items():
        (folder / name).write_bytes(data)
    src = folder / "model.gltf"
    assert src.exists(), sorted(files)
    got = _imported(import_mesh(src, "gltf_scan", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    _assert_same_vertex_set(got.vertices, mesh.vertices - _centre(mesh.vertices))
    assert np.array_equal(got.texture, texture)


def test_gltf_uv_origin_top_left_and_node_transform_are_converted(tmp_path: Path) -> None:
    import base64
    import json

    positions = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], dtype=np.float32)
    texcoords = np.array([[0, 0], [1, 0], [0, 1]], dtype=np.float32)  # glTF: (0, 0) is the image's top-left
    indices = np.array([0, 1, 2, 0], dtype=np.uint16)  # padded to 4 bytes
    blob = positions.tobytes() + texcoords.tobytes() + indices.tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "translation": [0.5, 0.0, 0.0]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}],
        "images": [{"uri": "tex.png"}],
        "buffers": [
            {
                "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode(),
                "byteLength": len(blob),
            }
        ],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 24},
            {"buffer": 0, "byteOffset": 60, "byteLength": 6},
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [0.1, 0.1, 0],
            },
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
    }
    (tmp_path / "tri.gltf").write_text(json.dumps(doc))
    texture = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], dtype=np.uint8)
    Image.fromarray(texture).save(tmp_path / "tex.png")
    got = read_mesh_file(tmp_path / "tri.gltf")
    idx = _assert_same_vertex_set(got.vertices, positions.astype(np.float64) + np.array([0.5, 0.0, 0.0]))
    assert np.allclose(got.uv, np.array([[0, 1], [1, 1], [0, 0]])[idx])  # AssetMesh: origin bottom-left
    assert np.array_equal(got.vertex_rgb(), np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]])[idx])


def test_glb_scene_parts_with_two_textures_are_baked_with_their_transforms(tmp_path: Path) -> None:
    mesh = _ellipsoid(1)
    red = np.tile(np.array([250, 10, 10], dtype=np.uint8), (4, 4, 1))
    blue = np.tile(np.array([10, 10, 250], dtype=np.uint8), (4, 4, 1))
    shift = np.eye(4)
    shift[:3, 3] = [0.2, 0.0, 0.0]
    scene = trimesh.Scene()
    scene.add_geometry(_pbr_textured(mesh, red), geom_name="a")
    scene.add_geometry(_pbr_textured(mesh, blue), geom_name="b", transform=shift)
    src = tmp_path / "two.glb"
    scene.export(src)
    got = read_mesh_file(src)
    assert got.texture is None and got.vertex_colors is not None
    expected = np.concatenate([mesh.vertices, mesh.vertices + np.array([0.2, 0.0, 0.0])])
    idx = _assert_same_vertex_set(got.vertices, expected)
    from_b = idx >= len(mesh.vertices)
    assert np.all(got.vertex_colors[~from_b] == red[0, 0])
    assert np.all(got.vertex_colors[from_b] == blue[0, 0])


def test_usda_applies_world_transform_meters_per_unit_and_display_colour(tmp_path: Path) -> None:
    src = tmp_path / "prism.usda"
    colours_linear = np.random.default_rng(7).random((12, 3))
    points, _, _ = _author_usd(src, meters_per_unit=0.01, display_color=(colours_linear, "vertex"))
    meta = import_mesh(src, "usda_prism", units="m", into=tmp_path / "user", clean=False, points=FEW_POINTS)
    got = _imported(meta)
    world_m = _hex_world(points, (1.0, 1.0, 1.0)) * 0.01
    idx = _assert_same_vertex_set(got.vertices, world_m - _centre(world_m))
    assert len(got.faces) == 2 * 4 + 6 * 2  # fans: hexagon -> 4, quad -> 2
    assert np.abs(got.vertex_colors.astype(int) - _srgb_from_linear_u8(colours_linear[idx]).astype(int)).max() <= 1
    assert parse_metadata(meta).units == "cm"  # the stage's metersPerUnit won over --units m


def test_usdc_without_meters_per_unit_uses_units_and_mirroring_keeps_faces_outward(tmp_path: Path) -> None:
    src = tmp_path / "prism.usdc"
    per_face = np.random.default_rng(8).random((8, 3))
    points, _, _ = _author_usd(src, meters_per_unit=None, scale=(1.0, -2.0, 1.0), display_color=(per_face, "uniform"))
    got = read_mesh_file(src, units="cm")
    world_m = _hex_world(points, (1.0, -2.0, 1.0)) * 0.01
    _assert_same_vertex_set(got.vertices, world_m)
    assert len(np.unique(got.vertex_colors, axis=0)) == 8  # uniform colours split vertices per face
    tri = got.vertices[got.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = np.einsum("ij,ij->i", normals, tri.mean(axis=1) - got.vertices.mean(axis=0))
    assert np.all(outward > 0)  # the mirroring scale flipped the winding back


def test_usd_suffix_is_read_too(tmp_path: Path) -> None:
    src = tmp_path / "prism.usd"
    points, _, _ = _author_usd(src, meters_per_unit=0.001)
    got = read_mesh_file(src, units="m")
    _assert_same_vertex_set(got.vertices, _hex_world(points, (1.0, 1.0, 1.0)) * 0.001)


def test_usdz_with_preview_surface_texture_keeps_texture_and_uv_seams(tmp_path: Path) -> None:
    from pxr import Sdf, UsdUtils

    work = tmp_path / "work"
    work.mkdir()
    texture = _texture(9, size=16)
    Image.fromarray(texture).save(work / "tex.png")
    points, _, indices = _author_usd(work / "prism.usda", meters_per_unit=0.01, texture_file="tex.png")
    out = tmp_path / "pkg"
    out.mkdir()
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(work / "prism.usda")), str(out / "prism.usdz"))
    (work / "tex.png").unlink()  # the texture must come from inside the package
    meta = import_mesh(out / "prism.usdz", "usdz_prism", into=tmp_path / "user", clean=False, points=FEW_POINTS)
    got = _imported(meta)
    world_m = _hex_world(points, (1.0, 1.0, 1.0)) * 0.01
    centred = world_m - _centre(world_m)
    _assert_same_vertex_set(got.vertices, centred)
    assert np.array_equal(got.texture, texture)
    st = _hex_st(points, indices)
    corners = np.c_[centred[indices] / 0.1, st]
    pairs = np.unique(np.round(corners, 6), axis=0)
    assert len(got.vertices) == len(pairs)  # split exactly at the seams
    d, _ = cKDTree(corners).query(np.c_[got.vertices / 0.1, got.uv])
    assert d.max() < 1e-5


# ------------------------------------------------------------------ pipeline behaviour


def test_clean_keeps_texture_seams_and_closes_a_small_hole(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    work = tmp_path / "work"
    work.mkdir()
    Image.fromarray(_texture(10)).save(work / "tex.png")
    _author_usd(work / "prism.usda", texture_file="tex.png")
    raw = read_mesh_file(work / "prism.usda")
    with caplog.at_level(logging.WARNING, logger="synthgen.assets.import_checks"):
        cleaned = _imported(import_mesh(work / "prism.usda", "cleaned", into=tmp_path / "user", points=FEW_POINTS))
    assert len(cleaned.vertices) == len(raw.vertices) and len(cleaned.faces) == len(raw.faces)
    assert cleaned.texture is not None and cleaned.uv is not None
    raw_c = raw.vertices - _centre(raw.vertices)
    d, _ = cKDTree(np.c_[raw_c / 0.1, raw.uv]).query(np.c_[cleaned.vertices / 0.1, cleaned.uv])
    assert d.max() < 1e-6
    assert "not watertight" not in caplog.text

    open_mesh = _ellipsoid()
    holed = tmp_path / "holed.ply"
    trimesh.Trimesh(open_mesh.vertices, open_mesh.faces[1:], process=False).export(holed)
    closed = _imported(import_mesh(holed, "closed", into=tmp_path / "user", points=FEW_POINTS))
    assert len(closed.faces) == len(open_mesh.faces)
    assert trimesh.Trimesh(*closed.welded(), process=False).is_watertight


def test_open_mesh_is_imported_with_a_logged_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    mesh = _ellipsoid()
    src = tmp_path / "open.ply"
    trimesh.Trimesh(mesh.vertices, mesh.faces[1:], process=False).export(src)
    with caplog.at_level(logging.WARNING, logger="synthgen.assets.import_checks"):
        meta = import_mesh(src, "open_scan", into=tmp_path / "user", clean=False, points=FEW_POINTS)
    assert meta.exists()
    assert "not watertight" in caplog.text and "open.ply" in caplog.text


def test_units_mm_scales_a_40_mm_box_to_0_04_m(tmp_path: Path) -> None:
    src = tmp_path / "box_mm.obj"
    box = trimesh.creation.box([40.0, 30.0, 20.0])
    box.apply_translation([100.0, 0.0, 0.0])
    box.export(src)
    info = parse_metadata(import_mesh(src, "box_mm", units="mm", into=tmp_path / "user", points=FEW_POINTS))
    assert info.units == "mm"
    assert np.allclose(info.bbox_size, [0.04, 0.03, 0.02], rtol=1e-9)
    assert np.allclose(info.bbox_min, [-0.02, -0.015, -0.01], rtol=1e-9)
    assert info.diameter == pytest.approx(np.sqrt(0.04**2 + 0.03**2 + 0.02**2), rel=1e-6)


def test_a_40_m_object_in_metres_suggests_units_mm(tmp_path: Path) -> None:
    src = tmp_path / "scan.obj"
    trimesh.creation.box([40.0, 1.0, 1.0]).export(src)
    with pytest.raises(
        ValueError, match=r"scan\.obj: diameter 40\.0\d* m with --units m .*did you mean --units mm \(0\.04"
    ):
        import_mesh(src, "huge", units="m", into=tmp_path / "user")
    assert not (tmp_path / "user").exists()


def test_a_usd_stage_with_the_wrong_meters_per_unit_says_to_fix_the_stage(tmp_path: Path) -> None:
    src = tmp_path / "prism.usda"
    _author_usd(src, meters_per_unit=1.0)  # 7 m across: the points are really cm
    with pytest.raises(ValueError, match=r"prism\.usda: .*metersPerUnit.*0\.01 \(cm\)"):
        import_mesh(src, "prism_m", units="cm", into=tmp_path / "user")


def test_decimation_reduces_faces_to_about_the_target(tmp_path: Path) -> None:
    mesh = _ellipsoid(4)  # 5120 faces
    src = tmp_path / "dense.ply"
    colours = np.tile(np.array([[90, 120, 200]], dtype=np.uint8), (len(mesh.vertices), 1))
    trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False).export(src)
    got = _imported(import_mesh(src, "decimated", into=tmp_path / "user", decimate=500, points=FEW_POINTS))
    assert abs(len(got.faces) - 500) <= 50
    assert np.all(got.vertex_colors == [90, 120, 200])
    assert trimesh.Trimesh(*got.welded(), process=False).is_watertight


def test_decimation_of_a_textured_mesh_keeps_the_texture(tmp_path: Path) -> None:
    mesh, texture = _ellipsoid(4), _texture(11)
    src = _textured_obj(tmp_path / "src", mesh, texture)
    got = _imported(import_mesh(src, "decimated_tex", into=tmp_path / "user", decimate=400, points=FEW_POINTS))
    assert abs(len(got.faces) - 400) <= 40
    assert np.array_equal(got.texture, texture)
    assert got.uv is not None and got.uv.min() > 0.0 and got.uv.max() < 1.0


def test_diameter_and_bbox_match_trimesh_measurements(tmp_path: Path) -> None:
    mesh = _ellipsoid()
    src = tmp_path / "scan.ply"
    mesh.export(src)
    info = parse_metadata(import_mesh(src, "measured", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    assert info.diameter == pytest.approx(pdist(mesh.vertices).max(), rel=1e-6)
    assert np.allclose(info.bbox_size, mesh.extents, rtol=1e-6)
    assert np.allclose(np.array(info.bbox_min) + np.array(info.bbox_size) / 2, 0.0, atol=1e-9)


def test_diameter_of_a_dense_smooth_mesh_is_exact(tmp_path: Path) -> None:
    mesh = _ellipsoid(6)  # 40962 vertices, all on the convex hull: too many to pair up in memory
    src = tmp_path / "dense.ply"
    mesh.export(src)
    info = parse_metadata(import_mesh(src, "dense", into=tmp_path / "user", clean=False, points=FEW_POINTS))
    centre = _centre(mesh.vertices)  # the point set is centrally symmetric: diameter = 2 max |p - c|
    assert info.diameter == pytest.approx(2 * np.linalg.norm(mesh.vertices - centre, axis=1).max(), rel=1e-7)


def test_model_points_are_10000_points_on_the_surface(tmp_path: Path) -> None:
    mesh = _ellipsoid()
    src = tmp_path / "scan.glb"
    mesh.export(src)
    meta = import_mesh(src, "sampled", into=tmp_path / "user", clean=False)
    points = np.load(tmp_path / "user" / "sampled" / "model_points_10000.npy")
    assert points.shape == (10_000, 3)
    got = _imported(meta)
    _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(*got.welded(), process=False), points)
    assert distance.max() < 1e-6
    assert np.array_equal(load_registry([tmp_path / "user"]).model_points("sampled"), points)


def test_metadata_parses_and_the_registry_finds_the_class(tmp_path: Path) -> None:
    src = tmp_path / "My Scan.ply"
    _ellipsoid().export(src)
    meta = import_mesh(src, "my_scan", into=tmp_path / "user", points=FEW_POINTS)
    assert meta == tmp_path / "user" / "my_scan.yaml"
    info = parse_metadata(meta)
    assert info.class_id == 1000 and info.mesh_path == (tmp_path / "user" / "my_scan" / "mesh.ply").resolve()
    assert info.source == "imported from My Scan.ply" and info.licence == "as the source file (user-provided)"
    assert info.symmetries_discrete == () and info.symmetries_continuous == () and not info.mirror_symmetric
    registry = load_registry([tmp_path / "user"])
    assert "my_scan" in registry and "die" in registry
    assert len(registry.mesh("my_scan").faces) == 320


def test_class_ids_count_up_from_1000_and_collisions_are_refused(tmp_path: Path) -> None:
    src = tmp_path / "scan.ply"
    _ellipsoid(1).export(src)
    into = tmp_path / "user"
    assert parse_metadata(import_mesh(src, "first", into=into, points=FEW_POINTS)).class_id == 1000
    assert parse_metadata(import_mesh(src, "second", into=into, points=FEW_POINTS)).class_id == 1001
    assert parse_metadata(import_mesh(src, "third", into=into, class_id=7, points=FEW_POINTS)).class_id == 7
    with pytest.raises(ValueError, match=r"--class-id 1001: already used by .*second\.yaml"):
        import_mesh(src, "fourth", into=into, class_id=1001)
    with pytest.raises(ValueError, match=r"--class-id 1: already used by .*die\.yaml"):
        import_mesh(src, "fourth", into=into, class_id=1)
    with pytest.raises(ValueError, match=r"--name 'first': class already exists in .*first\.yaml"):
        import_mesh(src, "first", into=into)
    with pytest.raises(ValueError, match=r"--name 'die': a built-in class has this name"):
        import_mesh(src, "die", into=into)


@pytest.mark.parametrize("name", ["Mug", "my-mug", "", "mug.v2", "mug scan"])
def test_bad_names_are_refused_with_the_rule(tmp_path: Path, name: str) -> None:
    src = tmp_path / "scan.ply"
    _ellipsoid(1).export(src)
    with pytest.raises(ValueError, match="lower-case letters, digits and '_'"):
        import_mesh(src, name, into=tmp_path / "user")


def test_unsupported_suffix_missing_file_unknown_units_and_empty_mesh(tmp_path: Path) -> None:
    stl = tmp_path / "scan.stl"
    _ellipsoid(1).export(stl)
    with pytest.raises(ValueError, match=r"scan\.stl: unsupported mesh format '\.stl' \(supported: \.obj, \.ply"):
        import_mesh(stl, "scan", into=tmp_path / "user")
    with pytest.raises(FileNotFoundError, match=r"nowhere\.obj"):
        import_mesh(tmp_path / "nowhere.obj", "scan", into=tmp_path / "user")
    ply = tmp_path / "scan.ply"
    _ellipsoid(1).export(ply)
    with pytest.raises(ValueError, match=r"scan\.ply: --units 'inch' unknown \(expected one of m, cm, mm\)"):
        import_mesh(ply, "scan", units="inch", into=tmp_path / "user")
    empty = tmp_path / "points.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match=r"points\.obj: no triangles found"):
        import_mesh(empty, "scan", into=tmp_path / "user")
    assert set(SUPPORTED_SUFFIXES) == {".obj", ".ply", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz"}


def test_a_failed_import_leaves_into_unchanged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = tmp_path / "scan.ply"
    _ellipsoid(1).export(src)
    into = tmp_path / "user"
    import_mesh(src, "kept", into=into, points=FEW_POINTS)
    before = sorted(p.relative_to(into) for p in into.rglob("*"))

    def broken_write(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr("synthgen.assets.importer.write_metadata", broken_write)
    with pytest.raises(OSError, match="disk full"):
        import_mesh(src, "lost", into=into, points=FEW_POINTS)
    assert sorted(p.relative_to(into) for p in into.rglob("*")) == before
    with pytest.raises(OSError, match="disk full"):
        import_mesh(src, "lost", into=tmp_path / "fresh", points=FEW_POINTS)
    assert not (tmp_path / "fresh").exists()


def test_import_tolerates_the_real_builtin_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SYNTHGEN_ASSETS_META")  # assets_meta/ as it is now: empty, partial or full
    src = tmp_path / "scan.ply"
    _ellipsoid(1).export(src)
    meta = import_mesh(src, "zz_test_user_scan", into=tmp_path / "user", points=FEW_POINTS)
    assert parse_metadata(meta).class_id >= 1000
