"""The naive Blender baseline the render benchmark compares BlenderRenderer against.

What a hand-written bpy script does for every image: reset Blender to factory settings,
import every object's PLY, build materials, lights, world and camera, render the colour,
then render a second time for the masks and depth (a 1-sample render with the Object
Index and Depth passes, as scripts and BlenderProc's separate segmentation pass do), and
read the files back. No persistent data, nothing kept between images. It is written to
be as fast as that approach allows (no artificial slowdowns): same samples and denoiser
as the spec, the same EXR reader and camera conversion as the real backend.

Import it from the repository root: `from bench.naive_blender import naive_render`.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from synthgen.scene.spec import SceneSpec

__all__ = ["naive_render"]


def naive_render(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Render one spec the naive way.

    Returns:
        rgb: (H, W, 3) float32 linear, premultiplied (black background).
        ids: (H, W) uint16 instance ids (0 background), from the second render.
        depth: (H, W) float32 z in metres, 0 where no object is seen.
        seconds: wall time of the whole call (scene reset, import, both renders, reading).
    """
    start = time.perf_counter()
    import bpy
    import mathutils

    from synthgen.render.blender import blender_camera_parameters, cv_to_blender_world, read_exr, texture_file_name

    tmp = Path(tempfile.mkdtemp(prefix="synthgen-naive-"))
    try:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = int(spec.render.samples)
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = bool(spec.render.denoise)
        scene.render.film_transparent = True
        scene.view_settings.view_transform = "Standard"

        cam = blender_camera_parameters(spec.camera)
        scene.render.resolution_x = cam["resolution_x"]
        scene.render.resolution_y = cam["resolution_y"]
        scene.render.resolution_percentage = 100
        scene.render.pixel_aspect_x = cam["pixel_aspect_x"]
        scene.render.pixel_aspect_y = cam["pixel_aspect_y"]
        cam_data = bpy.data.cameras.new("camera")
        for key in ("lens", "sensor_width", "sensor_fit", "shift_x", "shift_y"):
            setattr(cam_data, key, cam[key])
        cam_data.clip_start = 1e-3
        camera = bpy.data.objects.new("camera", cam_data)
        scene.collection.objects.link(camera)
        scene.camera = camera

        world = bpy.data.worlds.new("world")
        scene.world = world
        background = world.node_tree.nodes["Background"]
        background.inputs["Color"].default_value = (spec.ambient, spec.ambient, spec.ambient, 1.0)
        background.inputs["Strength"].default_value = 1.0

        for obj_spec in spec.objects:
            folder = Path(obj_spec.mesh_folder)
            bpy.ops.wm.ply_import(filepath=str(folder / "mesh.ply"))
            obj = bpy.context.selected_objects[0]
            obj.data.shade_smooth()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = obj_spec.R_array, obj_spec.t_array
            obj.matrix_world = mathutils.Matrix(cv_to_blender_world(T).tolist())
            obj.pass_index = obj_spec.instance_id
            obj.data.materials.append(_material(bpy, obj_spec, folder, texture_file_name(folder / "mesh.ply")))

        for k, light in enumerate(spec.lights):
            data = bpy.data.lights.new(f"light{k}", type="POINT")
            data.energy = light.power_w
            data.color = light.color
            data.shadow_soft_size = light.radius_m
            obj = bpy.data.objects.new(f"light{k}", data)
            scene.collection.objects.link(obj)
            T = np.eye(4)
            T[:3, 3] = light.position
            obj.matrix_world = mathutils.Matrix(cv_to_blender_world(T).tolist())

        # Render 1: colour, written by the render itself.
        image = scene.render.image_settings
        image.file_format = "OPEN_EXR"
        image.color_mode = "RGBA"
        image.color_depth = "32"
        image.exr_codec = "NONE"
        scene.render.filepath = str(tmp / "colour.exr")
        bpy.ops.render.render(write_still=True)
        colour = read_exr(tmp / "colour.exr")
        rgb = np.stack([colour["R"], colour["G"], colour["B"]], axis=-1)

        # Render 2: segmentation and depth, 1 sample, passes through the compositor.
        scene.cycles.samples = 1
        scene.cycles.use_denoising = False
        layer = scene.view_layers[0]
        layer.use_pass_object_index = True
        layer.use_pass_z = True
        tree = bpy.data.node_groups.new("compositor", type="CompositorNodeTree")
        scene.compositing_node_group = tree
        layers = tree.nodes.new("CompositorNodeRLayers")
        out = tree.nodes.new("CompositorNodeOutputFile")
        out.directory = str(tmp) + "/"
        out.file_name = ""
        for stem, source in (("ids", "Object Index"), ("depth", "Depth")):
            out.file_output_items.new("FLOAT", stem)
            tree.links.new(layers.outputs[source], out.inputs[stem])
        fmt = out.format
        fmt.media_type, fmt.file_format, fmt.color_depth, fmt.exr_codec = "IMAGE", "OPEN_EXR", "32", "NONE"
        bpy.ops.render.render(write_still=False)
        ids = np.rint(read_exr(tmp / "ids.exr")["R"]).astype(np.uint16)
        depth = np.where(ids > 0, read_exr(tmp / "depth.exr")["R"], 0.0).astype(np.float32)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rgb, ids, depth, time.perf_counter() - start


def _material(bpy, obj_spec, folder: Path, texture: str | None):
    """Principled BSDF fed by the texture (or the PLY's colours) through Hue/Saturation/Value,
    between the Gamma 1/2.2 and 2.2 nodes, as synthgen.render.blender applies the jitter
    (its module docstring, "Material jitter")."""
    mat = bpy.data.materials.new(f"material{obj_spec.instance_id}")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    hsv = nodes.new("ShaderNodeHueSaturation")
    m = obj_spec.material
    hsv.inputs["Hue"].default_value = (0.5 + m.hue_shift) % 1.0
    hsv.inputs["Saturation"].default_value = m.saturation_scale
    hsv.inputs["Value"].default_value = m.value_scale
    encode, decode = nodes.new("ShaderNodeGamma"), nodes.new("ShaderNodeGamma")
    encode.inputs["Gamma"].default_value, decode.inputs["Gamma"].default_value = 1 / 2.2, 2.2
    if texture is not None:
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.load(str(folder / texture))
        links.new(tex.outputs["Color"], encode.inputs["Color"])
    else:
        col = nodes.new("ShaderNodeVertexColor")
        col.layer_name = "Col"
        links.new(col.outputs["Color"], encode.inputs["Color"])
    links.new(encode.outputs["Color"], hsv.inputs["Color"])
    links.new(hsv.outputs["Color"], decode.inputs["Color"])
    links.new(decode.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = m.roughness
    bsdf.inputs["Specular IOR Level"].default_value = m.specular
    return mat
