"""Blender Cycles backend: one persistent scene, updated in place for every SceneSpec.

The scene is built once per renderer (factory settings, Cycles with persistent data,
camera, world, compositor) and every mesh folder is imported once; each class keeps a
pool of instances (objects sharing one mesh datablock, each with its own material so the
jitter is per instance), grown on demand; unused ones are made invisible to all rays.
Per image only poses, pass indices, material values, lights, ambient, camera intrinsics,
resolution, samples and the sampling seed change. Colour, Object Index and Depth come out
of one render as three uncompressed EXRs written by the compositor into a private temp
folder, read back with OpenImageIO (`read_exr`) and deleted.

OpenImageIO beside bpy: the OpenImageIO wheel (3.0.x) and bpy each bundle their own
libOpenImageIO under different sonames (libOpenImageIO.so.3.0.21, libOpenImageIO.so.3.0),
and the wheel links OpenEXR statically with hidden symbols, so both load into one process
in either import order (checked with LD_DEBUG=bindings: no symbol of one binds to the
other), and reading the passes in the bpy process is safe. OpenImageIO is imported on
the first read.

Pixel convention (verified against synthgen.core.silhouette / synthgen.core.raster in the tests):
Cycles traces sample 0 of every pixel through the pixel centre and writes the data passes
(Object Index, Depth) from that sample alone, so ids and depth are those of the surface
seen at the OpenCV pixel centre (u, v), exact and never filtered; colour and alpha are
anti-aliased over all samples (Blackman-Harris, 1.5 px). Cycles' Depth pass is the planar
z along the optical axis (not the ray length), in metres.

Material jitter: MaterialSpec's HSV jitter goes through Blender's Hue/Saturation/Value
node (Factor 1). The node (Cycles svm_node_hsv) turns its input colour c into (H, S, V)
(the same HSV as synthgen.core.colour.adjust_hsv, hue in turns), then
    H' = frac(H + Hue + 0.5),  S' = clamp(S * Saturation, 0, 1),  V' = V * Value,
and back to RGB, clamped at 0 only. The inputs are set to
    Hue = (0.5 + hue_shift) mod 1,  Saturation = saturation_scale,  Value = value_scale,
which give adjust_hsv's hue shift and saturation scale exactly. Two things differ from
the numpy jitter of the Mitsuba backend (srgb_to_linear(adjust_hsv(c, ...)) on the sRGB
texture c):
  - V' is not clipped to 1 (adjust_hsv clips): they differ where V * value_scale > 1;
  - the node sees the linear colour re-encoded with a 2.2 power (Gamma nodes) and its
    output is decoded with 2.2, instead of the sRGB curve (at most 0.034 apart in
    encoded value): the base colour is adjust_hsv(linear(c) ** (1 / 2.2), ...) ** 2.2.
With no jitter the two Gamma nodes cancel; with jitter in the default ranges the base
colours agree with the numpy jitter to about 0.02 in linear light
(tests/test_render_blender.py renders flat colour patches and checks both statements).
The Gamma pair is kept so that renders stay byte-identical to earlier ones; an exact sRGB
encode and decode would take per-channel math nodes.

Blender's Python is not thread-safe and its data is global: one renderer per process.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile
import time
import weakref
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.mesh import read_ply
from synthgen.core.geometry import check_intrinsics
from synthgen.render.base import RenderError
from synthgen.scene.spec import CameraSpec, LightSpec, MaterialSpec, ObjectSpec, RenderResult, SceneSpec

__all__ = [
    "BlenderRenderer",
    "MissingAssetError",
    "blender_camera_parameters",
    "cv_to_blender_world",
    "read_exr",
    "texture_file_name",
]

# Blender's camera looks down its -Z with +Y up; OpenCV's looks down +Z with +Y down.
_CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
_SENSOR_WIDTH_MM = 36.0  # arbitrary: only lens / sensor_width matters
_PASSES = ("rgba", "ids", "depth")  # file stems written by the compositor
_BACKGROUND_DEPTH = 1e9  # Cycles writes 1e10 where no surface is hit
_ID_TOLERANCE = 1e-3  # Object Index values further than this from an integer mean a blended id
_RAY_VISIBILITY = (
    "visible_camera", "visible_diffuse", "visible_glossy", "visible_transmission", "visible_volume_scatter",
    "visible_shadow",
)  # fmt: skip


class MissingAssetError(RenderError, FileNotFoundError):
    """A mesh folder, its mesh.ply or the texture the PLY names does not exist."""


def cv_to_blender_world(T_cv: np.ndarray) -> np.ndarray:
    """Map a 4x4 transform in the OpenCV camera frame into Blender's world frame.

    The only place the frame convention lives. The Blender camera sits at the world
    origin with identity orientation (looking down -Z, +Y up), so the OpenCV camera frame
    (x right, y down, z forward) is the world frame rotated by diag(1, -1, -1):
    T_world = diag(1, -1, -1, 1) @ T_cv. For a pose [R|t] (x_cam = R x + t) this gives
    the object's matrix_world; for a point light at p_cv use T = [I|p_cv].

    Args:
        T_cv: (4, 4) float, rigid transform into the OpenCV camera frame (metres).

    Returns:
        (4, 4) float64 transform into Blender's world frame.
    """
    T_cv = np.asarray(T_cv, dtype=np.float64)
    if T_cv.shape != (4, 4):
        raise ValueError(f"T_cv must be 4x4, got {T_cv.shape}")
    return _CV_TO_BLENDER @ T_cv


def blender_camera_parameters(camera: CameraSpec) -> dict[str, Any]:
    """Blender camera settings that reproduce an OpenCV pinhole K on a width x height image.

    OpenCV pixel (u, v) has its centre at integer coordinates; Blender's raster puts pixel
    corners at integers, so the image centre (no shift) is u = (W - 1) / 2, v = (H - 1) / 2.
    The sensor is fitted horizontally: fx = lens / sensor_width * W; shifts are in units of
    W; fy != fx is expressed through a non-square pixel aspect (fy / fx = aspect_x / aspect_y).

    Returns:
        dict with lens (mm), sensor_width (mm), sensor_fit, shift_x, shift_y,
        pixel_aspect_x, pixel_aspect_y, resolution_x, resolution_y.

    Raises:
        ValueError: K is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (Blender
            has no skew), or the image size is not positive.
    """
    K = camera.K_array
    width, height = int(camera.width), int(camera.height)
    if width <= 0 or height <= 0:
        raise ValueError(f"camera size must be positive, got {width}x{height}")
    K = check_intrinsics(K, "camera.K")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ratio = fy / fx
    aspect_x, aspect_y = (ratio, 1.0) if ratio >= 1.0 else (1.0, 1.0 / ratio)
    # Vertical shift is measured in horizontal pixels, vertical pixels are aspect_y/aspect_x of those.
    ycor = aspect_y / aspect_x
    return {
        "lens": fx * _SENSOR_WIDTH_MM / width,
        "sensor_width": _SENSOR_WIDTH_MM,
        "sensor_fit": "HORIZONTAL",
        "shift_x": ((width - 1) / 2.0 - cx) / width,
        "shift_y": (cy - (height - 1) / 2.0) * ycor / width,
        "pixel_aspect_x": aspect_x,
        "pixel_aspect_y": aspect_y,
        "resolution_x": width,
        "resolution_y": height,
    }


def texture_file_name(ply_path: str | Path) -> str | None:
    """The file named by the PLY's `comment TextureFile` header line, or None."""
    with open(ply_path, "rb") as fh:
        head = fh.read(4096).decode("ascii", "replace")
    for line in head.split("end_header", 1)[0].splitlines():
        if line.startswith("comment TextureFile "):
            return line.split(" ", 2)[2].strip()
    return None


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """Read the channels of an OpenEXR file with OpenImageIO (the compositor's passes here).

    Any file the OpenEXR library reads (scanline or tiled, any compression); of a
    multi-part file, the first part. Values are not rescaled: half and float channels come
    back as float32 (half widened exactly), uint channels as uint32 (OpenImageIO would
    normalise them to [0, 1] if read as float). Channel names are the file's (a Blender
    BW pass is "V", an RGBA one "R", "G", "B", "A"); look them up by name, as OpenImageIO
    may reorder them (colour and alpha first).

    Returns:
        channel name -> (H, W) array of the data window, row 0 = top.

    Raises:
        ImportError: OpenImageIO is not installed (the message says what to install).
        FileNotFoundError: the file does not exist.
        ValueError: naming the file when it is not an OpenEXR file, is a deep image, or
            cannot be read (OpenImageIO's message quoted).
    """
    try:
        import OpenImageIO as oiio
    except ImportError as exc:
        install = "pip install 'OpenImageIO>=3.0.21,<3.1'"
        raise ImportError(f"{path}: reading EXRs needs OpenImageIO ({exc}); {install}") from exc
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such EXR file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ValueError(f"{path}: not a readable OpenEXR file ({oiio.geterror() or 'OpenImageIO gave no reason'})")
    try:
        if inp.format_name() != "openexr":
            raise ValueError(f"{path}: not an OpenEXR file (OpenImageIO reads it as {inp.format_name()})")
        spec = inp.spec()
        if spec.deep:
            raise ValueError(f"{path}: deep EXR; expected flat image channels")
        names = list(spec.channelnames)
        formats = list(spec.channelformats) or [spec.format] * len(names)
        integer = [fmt.basetype == oiio.UINT for fmt in formats]
        if any(integer):  # one read per channel, each in its own type
            reads = [(c, c + 1, oiio.UINT if integer[c] else oiio.FLOAT) for c in range(len(names))]
        else:
            reads = [(0, len(names), oiio.FLOAT)]
        planes: dict[str, np.ndarray] = {}
        for begin, end, fmt in reads:
            data = inp.read_image(0, 0, begin, end, fmt)
            if data is None:
                raise ValueError(f"{path}: channels {names[begin:end]} unreadable ({inp.geterror()})")
            data = np.asarray(data).reshape(spec.height, spec.width, end - begin)
            for k in range(end - begin):
                planes[names[begin + k]] = np.ascontiguousarray(data[..., k])
        return planes
    finally:
        inp.close()


@dataclass
class _Instance:
    obj: Any
    hsv: Any
    bsdf: Any


@dataclass
class _MeshClass:
    name: str
    mesh: Any
    image: Any | None
    color_attribute: str | None
    instances: list[_Instance] = field(default_factory=list)


def _import_bpy():
    """Import the bpy wheel, also in a process spawned by one that had already imported it.

    Importing bpy puts Blender's script folders (.../bpy/5.0/scripts/modules, which hold
    a pure-Python `bpy` package) on sys.path; multiprocessing's spawn hands that sys.path
    to its children, where that package then shadows the wheel ("No module named
    '_bpy'"). Those folders are dropped and the import retried; bpy adds them back itself.
    """
    import sys

    try:
        import bpy
    except ModuleNotFoundError as exc:
        if exc.name != "_bpy":
            raise
        sys.modules.pop("bpy", None)
        sys.path[:] = [p for p in sys.path if "/bpy/" not in p.replace("\\", "/")]
        import bpy
    return bpy


class BlenderRenderer:
    """Render SceneSpecs with Blender Cycles in one persistent scene.

    Args:
        device: "auto" (a CUDA / OptiX / HIP / oneAPI / Metal device when Cycles reports
            one, else the CPU), "cpu", "gpu" (any of those, or fail), or a device type by name.
        quiet: send Blender's per-render log lines (which go to the process's stdout) to a
            log file in the temp folder; its tail is quoted when a render fails.

    Raises:
        RenderError: bpy cannot be imported, or the named device type has no device.
    """

    name = "blender"

    def __init__(self, device: str = "auto", quiet: bool = True):
        try:
            bpy = _import_bpy()
        except ImportError as exc:
            raise RenderError(f"blender: cannot import bpy ({exc}); install the bpy wheel") from exc
        self._bpy = bpy
        self._device_request = device
        self._tmp = Path(tempfile.mkdtemp(prefix="synthgen-blender-"))
        self._cleanup = weakref.finalize(self, shutil.rmtree, self._tmp, ignore_errors=True)
        self._log = self._tmp / "blender.log" if quiet else None
        self._closed = False
        with _stdout_to(self._log):
            self._build_scene()

    # ---------------------------------------------------------------- scene setup

    def _build_scene(self) -> None:
        bpy = self._bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        self._token = f"{id(self)}-{time.monotonic_ns()}"
        scene["synthgen_renderer"] = self._token
        self._scene = scene
        self._classes: dict[str, _MeshClass] = {}
        self._lights: list[Any] = []

        scene.render.engine = "CYCLES"
        self._device = self._select_device(self._device_request)
        cycles = scene.cycles
        cycles.use_adaptive_sampling = False  # exactly `samples` per pixel
        cycles.use_denoising = False
        cycles.denoiser = "OPENIMAGEDENOISE"
        scene.render.film_transparent = True
        scene.render.resolution_percentage = 100
        scene.render.use_persistent_data = True  # keep Cycles' scene and BVHs between renders
        scene.render.use_compositing = True
        scene.render.use_sequencer = False
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.view_settings.gamma = 1.0
        layer = scene.view_layers[0]
        layer.use_pass_combined = True
        layer.use_pass_z = True
        layer.use_pass_object_index = True

        cam_data = bpy.data.cameras.new("synthgen_camera")
        cam_data.clip_start = 1e-3
        cam_data.clip_end = 1e3
        camera = bpy.data.objects.new("synthgen_camera", cam_data)
        scene.collection.objects.link(camera)
        camera.matrix_world = _matrix(np.eye(4))
        scene.camera = camera
        self._camera = camera

        world = bpy.data.worlds.new("synthgen_world")
        scene.world = world
        nodes = world.node_tree.nodes
        nodes.clear()
        background = nodes.new("ShaderNodeBackground")
        output = nodes.new("ShaderNodeOutputWorld")
        world.node_tree.links.new(background.outputs["Background"], output.inputs["Surface"])
        background.inputs["Strength"].default_value = 1.0
        self._background = background

        tree = bpy.data.node_groups.new("synthgen_compositor", type="CompositorNodeTree")
        scene.compositing_node_group = tree
        layers = tree.nodes.new("CompositorNodeRLayers")
        out = tree.nodes.new("CompositorNodeOutputFile")
        out.directory = str(self._tmp) + "/"
        out.file_name = ""
        out.save_as_render = False
        _exr_format(out.format, "RGBA")
        for stem, socket_type, source, mode in (
            ("rgba", "RGBA", "Image", "RGBA"),
            ("ids", "FLOAT", "Object Index", "BW"),
            ("depth", "FLOAT", "Depth", "BW"),
        ):
            item = out.file_output_items.new(socket_type, stem)
            item.override_node_format = True
            item.save_as_render = False
            _exr_format(item.format, mode)
            tree.links.new(layers.outputs[source], out.inputs[stem])

    def _select_device(self, device: str) -> str:
        bpy, scene = self._bpy, self._bpy.context.scene
        request = device.upper()
        scene.cycles.device = "CPU"
        if request == "CPU":
            return "CPU"
        prefs = bpy.context.preferences.addons["cycles"].preferences
        kinds = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL") if request in ("AUTO", "GPU") else (request,)
        for kind in kinds:
            try:
                prefs.compute_device_type = kind
            except TypeError:  # not a device type of this build (e.g. METAL off macOS)
                continue
            prefs.get_devices()
            found = [d for d in prefs.devices if d.type == kind]
            if found:
                for d in prefs.devices:
                    d.use = d.type == kind
                scene.cycles.device = "GPU"
                return f"{kind} ({', '.join(sorted({d.name for d in found}))})"
        if request != "AUTO":
            raise RenderError(
                f"blender: no {request} device found (expected auto, cpu, gpu, optix, cuda, hip, oneapi or metal)"
            )
        prefs.compute_device_type = "NONE"
        return "CPU"

    def _ensure_scene(self) -> None:
        """Rebuild when someone else reset Blender (another renderer, a factory reset)."""
        if self._closed:
            raise RenderError("blender: renderer is closed")
        # Only the context scene is read: after a reset the objects this renderer holds are freed.
        if self._bpy.context.scene.get("synthgen_renderer") != self._token:
            with _stdout_to(self._log):
                self._build_scene()

    # ---------------------------------------------------------------- assets

    def _mesh_class(self, spec: ObjectSpec) -> tuple[str, _MeshClass]:
        key = str(Path(spec.mesh_folder).resolve())
        if key not in self._classes:
            self._classes[key] = self._import_class(spec.class_name, Path(key))
        return key, self._classes[key]

    def _import_class(self, class_name: str, folder: Path) -> _MeshClass:
        bpy = self._bpy
        ply = folder / "mesh.ply"
        if not folder.is_dir():
            raise MissingAssetError(f"blender: class {class_name!r}: mesh folder {folder} does not exist")
        if not ply.is_file():
            raise MissingAssetError(f"blender: class {class_name!r}: {ply} does not exist (expected mesh.ply)")
        texture = texture_file_name(ply)
        if texture is not None and not (folder / texture).is_file():
            raise MissingAssetError(
                f"blender: class {class_name!r}: texture {folder / texture} named in {ply} is missing"
            )
        try:
            asset = read_ply(ply)
        except ValueError as exc:
            raise RenderError(f"blender: {exc}") from exc

        mesh = bpy.data.meshes.new(class_name)
        n, m = len(asset.vertices), len(asset.faces)
        mesh.vertices.add(n)
        mesh.vertices.foreach_set("co", asset.vertices.astype(np.float32).ravel())
        mesh.loops.add(3 * m)
        mesh.loops.foreach_set("vertex_index", asset.faces.astype(np.int32).ravel())
        mesh.polygons.add(m)
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
        mesh.update(calc_edges=True)
        color_attribute = None
        if asset.uv is not None:
            layer = mesh.uv_layers.new(name="UVMap")
            layer.uv.foreach_set("vector", asset.uv[asset.faces].astype(np.float32).ravel())
        if asset.vertex_colors is not None:
            color_attribute = "Col"
            attr = mesh.color_attributes.new(color_attribute, "BYTE_COLOR", "POINT")
            rgba = np.ones((n, 4), dtype=np.float32)
            rgba[:, :3] = asset.vertex_colors / 255.0
            attr.data.foreach_set("color_srgb", rgba.ravel())  # stored as sRGB bytes, shaded linear
        mesh.shade_smooth()  # the meshes are finely tessellated smooth surfaces
        mesh.materials.append(None)  # one slot; each instance links its own material to it
        image = None
        if texture is not None and asset.uv is not None:
            image = bpy.data.images.load(str(folder / texture), check_existing=True)
            image.colorspace_settings.name = "sRGB"
        return _MeshClass(class_name, mesh, image, color_attribute)

    def _new_instance(self, cls: _MeshClass) -> _Instance:
        bpy = self._bpy
        k = len(cls.instances)
        obj = bpy.data.objects.new(f"{cls.name}.{k:03d}"[:63], cls.mesh)
        self._scene.collection.objects.link(obj)
        mat = bpy.data.materials.new(f"{cls.name}.{k:03d}"[:63])
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        nodes.clear()
        output = nodes.new("ShaderNodeOutputMaterial")
        bsdf = nodes.new("ShaderNodeBsdfPrincipled")
        hsv = nodes.new("ShaderNodeHueSaturation")
        hsv.inputs["Factor"].default_value = 1.0
        # MaterialSpec's HSV jitter acts on sRGB-encoded colour (synthgen.core.colour.adjust_hsv,
        # as the Mitsuba backend applies it); Blender's colour nodes see linear values, so
        # the jitter sits between an encode and a decode: gamma 2.2, not the sRGB curve
        # ("Material jitter" in the module docstring: what that and the node's own math change).
        encode = nodes.new("ShaderNodeGamma")
        encode.inputs["Gamma"].default_value = 1 / 2.2
        decode = nodes.new("ShaderNodeGamma")
        decode.inputs["Gamma"].default_value = 2.2
        if cls.image is not None:
            source = nodes.new("ShaderNodeTexImage")
            source.image = cls.image
            source.interpolation = "Linear"
            links.new(source.outputs["Color"], encode.inputs["Color"])
        elif cls.color_attribute is not None:
            source = nodes.new("ShaderNodeVertexColor")
            source.layer_name = cls.color_attribute
            links.new(source.outputs["Color"], encode.inputs["Color"])
        else:
            encode.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
        links.new(encode.outputs["Color"], hsv.inputs["Color"])
        links.new(hsv.outputs["Color"], decode.inputs["Color"])
        links.new(decode.outputs["Color"], bsdf.inputs["Base Color"])
        links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
        bsdf.inputs["Metallic"].default_value = 0.0
        slot = obj.material_slots[0]
        slot.link = "OBJECT"
        slot.material = mat
        inst = _Instance(obj, hsv, bsdf)
        cls.instances.append(inst)
        return inst

    def _light(self, k: int) -> Any:
        bpy = self._bpy
        while len(self._lights) <= k:
            data = bpy.data.lights.new(f"synthgen_light.{len(self._lights):03d}", type="POINT")
            obj = bpy.data.objects.new(data.name, data)
            self._scene.collection.objects.link(obj)
            self._lights.append(obj)
        return self._lights[k]

    # ---------------------------------------------------------------- per image

    def _apply(self, spec: SceneSpec) -> None:
        scene = self._scene
        params = blender_camera_parameters(spec.camera)
        cam = self._camera.data
        cam.sensor_fit = params["sensor_fit"]
        cam.sensor_width = params["sensor_width"]
        cam.lens = params["lens"]
        cam.shift_x = params["shift_x"]
        cam.shift_y = params["shift_y"]
        render = scene.render
        render.resolution_x = params["resolution_x"]
        render.resolution_y = params["resolution_y"]
        render.pixel_aspect_x = params["pixel_aspect_x"]
        render.pixel_aspect_y = params["pixel_aspect_y"]

        samples = int(spec.render.samples)
        if samples < 1:
            raise ValueError(f"render.samples must be >= 1, got {samples}")
        scene.cycles.samples = samples
        scene.cycles.use_denoising = bool(spec.render.denoise)
        scene.cycles.seed = zlib.crc32(repr(tuple(spec.seed_path)).encode()) & 0x7FFFFFFF

        a = float(spec.ambient)
        self._background.inputs["Color"].default_value = (a, a, a, 1.0)

        used: dict[str, int] = {}
        for obj_spec in spec.objects:
            key, cls = self._mesh_class(obj_spec)
            k = used.get(key, 0)
            used[key] = k + 1
            inst = cls.instances[k] if k < len(cls.instances) else self._new_instance(cls)
            self._place(inst, obj_spec)
        for key, cls in self._classes.items():
            for inst in cls.instances[used.get(key, 0) :]:
                self._hide(inst.obj)

        for k, light_spec in enumerate(spec.lights):
            self._place_light(self._light(k), light_spec)
        for obj in self._lights[len(spec.lights) :]:
            self._hide(obj)

    def _hide(self, obj: Any) -> None:
        """Take an unused pool object out of the image, leaving it in the scene.

        Cycles leaks memory every time an object leaves and re-enters its scene
        (hide_render): measured about 150 MB over 1000 renders alternating classes for
        meshes, and for lights about 1.2 kB per image (bench/soak.py --vary classes: the
        heap in use rose 2.3 MB over 2,000 renders of a 1-light and a 3-light scene taking
        turns, and stayed within 0.02 MB once unused lights stayed in at zero power).
        So meshes are hidden with their ray-visibility flags and lights by a power of
        zero (Cycles leaves a light without contribution out of its light sampling).
        """
        if obj.type == "LIGHT":
            if obj.data.energy != 0.0:
                obj.data.energy = 0.0
            return
        obj.pass_index = 0
        for flag in _RAY_VISIBILITY:
            if getattr(obj, flag):
                setattr(obj, flag, False)

    def _show(self, obj: Any) -> None:
        if obj.type == "LIGHT":
            if obj.hide_render:
                obj.hide_render = False
            return
        for flag in _RAY_VISIBILITY:
            if not getattr(obj, flag):
                setattr(obj, flag, True)

    def _place(self, inst: _Instance, spec: ObjectSpec) -> None:
        T = np.eye(4)
        T[:3, :3] = spec.R_array
        T[:3, 3] = spec.t_array
        obj = inst.obj
        obj.matrix_world = _matrix(cv_to_blender_world(T))
        obj.pass_index = int(spec.instance_id)
        self._show(obj)
        _set_material(inst, spec.material)

    def _place_light(self, obj: Any, spec: LightSpec) -> None:
        T = np.eye(4)
        T[:3, 3] = spec.position
        obj.matrix_world = _matrix(cv_to_blender_world(T))
        data = obj.data
        data.energy = float(spec.power_w)
        data.color = tuple(float(c) for c in spec.color)
        data.shadow_soft_size = float(spec.radius_m)
        self._show(obj)

    # ---------------------------------------------------------------- render

    def render(self, spec: SceneSpec) -> RenderResult:
        """Render one SceneSpec (see RenderResult for the outputs' exact meaning).

        Raises:
            MissingAssetError: a mesh folder, mesh.ply or texture is missing (names it).
            RenderError: Blender failed, wrote no output, or wrote inconsistent passes.
        """
        start = time.perf_counter()
        bpy = self._bpy
        self._ensure_scene()
        ids_expected = [int(o.instance_id) for o in spec.objects]
        if len(set(ids_expected)) != len(ids_expected) or any(not 1 <= i < 2**15 for i in ids_expected):
            raise ValueError(f"instance ids must be unique and in 1..32767, got {ids_expected}")
        self._apply(spec)
        paths = {stem: self._tmp / f"{stem}.exr" for stem in _PASSES}
        self._tmp.mkdir(parents=True, exist_ok=True)  # a tmp cleaner may have removed it
        for path in self._tmp.glob("*.exr"):
            path.unlink()  # stale files must never pass for this render's output
        render_start = time.perf_counter()
        try:
            with _stdout_to(self._log):
                status = bpy.ops.render.render(write_still=False)
        except Exception as exc:  # bpy raises RuntimeError with Blender's report text
            raise RenderError(f"blender: render failed: {exc}{self._log_tail()}") from exc
        render_seconds = time.perf_counter() - render_start
        if "FINISHED" not in status:
            raise RenderError(f"blender: render did not finish (status {sorted(status)}){self._log_tail()}")
        try:
            planes = {stem: read_exr(self._find_output(stem, path)) for stem, path in paths.items()}
        except ValueError as exc:
            raise RenderError(f"blender: unreadable pass: {exc}") from exc
        finally:
            for path in self._tmp.glob("*.exr"):
                path.unlink()
        result = self._assemble(spec, planes)
        result.info.update(
            renderer="blender",
            blender_version=bpy.app.version_string,
            device=self._device,
            samples=int(spec.render.samples),
            denoise=bool(spec.render.denoise),
            render_seconds=render_seconds,
            total_seconds=time.perf_counter() - start,
        )
        return result

    def _find_output(self, stem: str, path: Path) -> Path:
        if path.is_file():
            return path
        found = sorted(self._tmp.glob(f"{stem}*.exr"))  # a frame number may be appended
        if not found:
            raise RenderError(
                f"blender: the compositor wrote no {stem} pass ({path} missing after the render){self._log_tail()}"
            )
        return found[0]

    def _log_tail(self, lines: int = 8) -> str:
        if self._log is None or not self._log.is_file():
            return ""
        tail = self._log.read_text(errors="replace").strip().splitlines()[-lines:]
        return "; Blender log: " + " | ".join(tail) if tail else ""

    def _assemble(self, spec: SceneSpec, planes: dict[str, dict[str, np.ndarray]]) -> RenderResult:
        height, width = spec.camera.height, spec.camera.width
        colour = planes["rgba"]
        try:
            rgb = np.stack([colour["R"], colour["G"], colour["B"]], axis=-1)
            alpha = colour["A"]
            raw_ids = _single_channel(planes["ids"])
            raw_depth = _single_channel(planes["depth"])
        except KeyError as exc:
            raise RenderError(f"blender: pass without the expected channel {exc}") from exc
        if rgb.shape[:2] != (height, width) or raw_ids.shape != (height, width):
            raise RenderError(f"blender: passes are {rgb.shape[1]}x{rgb.shape[0]}, expected {width}x{height}")
        ids = np.rint(raw_ids)
        if np.abs(raw_ids - ids).max(initial=0.0) > _ID_TOLERANCE:
            raise RenderError("blender: Object Index pass holds non-integer (blended) values")
        allowed = np.array([0, *(o.instance_id for o in spec.objects)])
        present = np.flatnonzero(np.bincount(ids.astype(np.int64).reshape(-1), minlength=1))  # faster than unique
        if not np.isin(present, allowed).all():
            raise RenderError(
                f"blender: Object Index pass holds ids {present.tolist()}, expected only {allowed.tolist()}"
            )
        ids = ids.astype(np.uint16)
        hit = ids > 0
        if not (np.isfinite(rgb).all() and np.isfinite(alpha).all()):
            raise RenderError("blender: colour pass holds NaN or infinite values")
        if hit.any() and not (alpha > 0).any():
            raise RenderError("blender: objects are in view (Object Index) but the colour pass is empty")
        if (raw_depth[hit] >= _BACKGROUND_DEPTH).any():
            raise RenderError("blender: Depth pass has no surface at pixels the Object Index pass covers")
        depth = np.where(hit, raw_depth, 0.0).astype(np.float32)
        return RenderResult(
            rgb=np.ascontiguousarray(rgb, dtype=np.float32),
            alpha=np.clip(alpha, 0.0, 1.0).astype(np.float32),
            instance_ids=ids,
            depth=depth,
            renderer=self.name,
        )

    def scene_counts(self) -> dict[str, int]:
        """Datablock counts (meshes, objects, materials, images, lights) for leak checks."""
        data = self._bpy.data
        return {
            "meshes": len(data.meshes),
            "objects": len(data.objects),
            "materials": len(data.materials),
            "images": len(data.images),
            "lights": len(data.lights),
        }

    def close(self) -> None:
        """Remove the temp folder; the Blender scene stays until the process ends."""
        self._closed = True
        self._cleanup()

    def __enter__(self) -> BlenderRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def _stdout_to(path: Path | None):
    """Point file descriptor 1 at `path` (truncated) for the block; None leaves it alone.

    Blender's C code logs every saved file and render progress to the process's stdout,
    which Python-level redirection cannot catch.
    """
    if path is None:
        yield
        return
    try:
        if sys.stdout is not None:
            sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no usable stdout: nothing to protect
        yield
        return
    target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.dup2(target, 1)
        yield
    finally:
        _flush_c_stdio()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(target)


def _flush_c_stdio() -> None:
    """fflush(NULL): C-buffered output must land in the log, not after the switch back."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):
        pass


def _single_channel(plane: dict[str, np.ndarray]) -> np.ndarray:
    for name in ("V", "Y", "R", "Z"):
        if name in plane:
            return plane[name]
    raise KeyError(f"one of V, Y, R, Z (found {sorted(plane)})")


def _exr_format(fmt: Any, color_mode: str) -> None:
    fmt.media_type = "IMAGE"
    fmt.file_format = "OPEN_EXR"
    fmt.color_depth = "32"
    fmt.exr_codec = "NONE"
    fmt.color_mode = color_mode


def _set_material(inst: _Instance, material: MaterialSpec) -> None:
    """Set an instance's material values ("Material jitter" in the module docstring); only changed sockets."""
    # Blender's Hue input is an offset around 0.5 (0.5 = unchanged) and wraps around.
    values = (
        (inst.hsv.inputs["Hue"], (0.5 + float(material.hue_shift)) % 1.0),
        (inst.hsv.inputs["Saturation"], float(material.saturation_scale)),
        (inst.hsv.inputs["Value"], float(material.value_scale)),
        (inst.bsdf.inputs["Roughness"], float(material.roughness)),
        (inst.bsdf.inputs["Specular IOR Level"], float(material.specular)),
    )
    for socket, value in values:
        if not math.isclose(socket.default_value, value, rel_tol=0.0, abs_tol=1e-7):
            socket.default_value = value  # unchanged values keep Cycles' compiled shader


def _matrix(T: np.ndarray) -> Any:
    import mathutils

    return mathutils.Matrix([[float(x) for x in row] for row in T])
