from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from synthgen.assets.die import build_die
from synthgen.assets.mesh import AssetMesh, load_asset_mesh, read_ply, save_asset_mesh


def colored_ball() -> AssetMesh:
    ball = trimesh.creation.icosphere(2, 0.05)
    colors = (np.random.default_rng(0).random((len(ball.vertices), 3)) * 255).astype(np.uint8)
    return AssetMesh(ball.vertices + [0.01, 0.02, 0.03], ball.faces, vertex_colors=colors)


def test_ply_round_trip_keeps_geometry_uvs_texture_and_colours(tmp_path):
    die = build_die()
    back = load_asset_mesh(save_asset_mesh(tmp_path / "die", die))
    assert np.array_equal(back.faces, die.faces)
    assert np.abs(back.vertices - die.vertices).max() < 1e-9  # float32 on disk, 16 mm object
    assert np.abs(back.uv - die.uv).max() < 1e-7
    assert np.array_equal(back.texture, die.texture)
    ball = colored_ball()
    back = read_ply(save_asset_mesh(tmp_path / "ball", ball))
    assert np.array_equal(back.vertex_colors, ball.vertex_colors)


def test_trimesh_reads_our_ply(tmp_path):
    ball = colored_ball()
    loaded = trimesh.load(save_asset_mesh(tmp_path / "ball", ball), process=False)
    assert np.allclose(loaded.vertices, ball.vertices, atol=1e-8)
    assert np.array_equal(loaded.visual.vertex_colors[:, :3], ball.vertex_colors)


def test_missing_texture_is_a_named_error(tmp_path):
    ply = save_asset_mesh(tmp_path / "die", build_die())
    (tmp_path / "die" / "texture.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"texture .*texture.png named in the PLY is missing"):
        load_asset_mesh(ply)


def test_non_ply_input_is_a_named_error(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"solid not a ply\n")
    with pytest.raises(ValueError, match=r"bad.ply: not a PLY file"):
        read_ply(bad)


@pytest.mark.slow
def test_blender_imports_uvs_and_vertex_colours(tmp_path):
    import bpy

    die_ply = save_asset_mesh(tmp_path / "die", build_die())
    ball = colored_ball()
    ball_ply = save_asset_mesh(tmp_path / "ball", ball)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.ply_import(filepath=str(die_ply))
    die_mesh = bpy.context.selected_objects[0].data
    assert len(die_mesh.vertices) == len(build_die().vertices)
    assert len(die_mesh.uv_layers) == 1
    bpy.ops.wm.ply_import(filepath=str(ball_ply))
    ball_mesh = bpy.context.selected_objects[0].data
    colors = np.array([c.color[:3] for c in ball_mesh.color_attributes[0].data])
    srgb = ball.vertex_colors / 255.0
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    assert np.abs(colors - linear).max() < 1e-3  # Blender converts sRGB vertex colours to linear


@pytest.mark.slow
def test_mitsuba_loads_uvs_and_vertex_colours(tmp_path):
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    die = build_die()
    mesh = mi.load_dict({"type": "ply", "filename": str(save_asset_mesh(tmp_path / "die", die))})
    assert mesh.vertex_count() == len(die.vertices) and mesh.has_vertex_texcoords()
    ball = colored_ball()
    mesh = mi.load_dict({"type": "ply", "filename": str(save_asset_mesh(tmp_path / "ball", ball))})
    colors = np.array(mesh.attribute_buffer("vertex_color")).reshape(-1, 3)
    assert np.array_equal(colors, ball.vertex_colors)  # raw 0..255: the backend normalises


def test_bpy_imports_after_pymeshlab_in_one_process():
    # Both wheels bundle libembree4; synthgen's pymeshlab import preloads bpy's newer copy.
    code = (
        "from synthgen.assets.meshlab import import_pymeshlab\n"
        "import_pymeshlab().MeshSet()\n"
        "import bpy\n"
        "print(bpy.app.version_string)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
