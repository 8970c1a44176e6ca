"""Mitsuba 3 backend: a SceneSpec rendered with the path tracer, plus an exact id/depth pass.

Two renders per image:

- RGB: the `path` integrator, `RenderSettings.samples` samples per pixel, the film's
  default (Gaussian) reconstruction filter, an RGBA film. Directly seen emitters are
  hidden, so the background is black with alpha 0: rgb comes out premultiplied and
  alpha is the anti-aliased coverage.
- ids and depth: the `aov` integrator, one ray per pixel through the pixel centre
  (`stratified` sampler without jitter, `box` filter, so nothing is filtered). In JIT
  variants it runs on the same scene and `shape_index` (the shape's registry id) names
  the object; in scalar variants, where that AOV holds pointer bits, it runs on one mesh
  merging every object and `prim_index` (a global triangle index) names it. `position`
  gives the hit point, whose z is the depth. (Mitsuba's own `depth` AOV is the ray length
  measured from the near-clip plane: neither z nor the distance to the eye.)

Frames: Mitsuba's world is the OpenCV camera frame (x right, y down, z forward, metres),
except that for fx != fy the world is stretched along y by fy / fx (Mitsuba's pinhole
has square pixels); `camera_geometry` is the one place that knows this.

RenderResult.info: renderer, mitsuba_version, variant, samples, render_seconds (time in
both mi.render calls, JIT evaluation included), total_seconds (the whole render()) and,
for JIT variants, scene_update_seconds (posing the kept meshes, uploads included, and
assembling the scene with Mitsuba's BVH build) and id_pass_seconds (the id/depth pass, part of render_seconds).
The variant (a GPU, LLVM or scalar one) is chosen by synthgen.render.mitsuba_variants.
Mitsuba is imported inside functions only, never when this module is imported.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.mesh import load_asset_mesh
from synthgen.core.colour import adjust_hsv, srgb_to_linear
from synthgen.core.geometry import check_intrinsics
from synthgen.render.base import RenderError
from synthgen.render.mitsuba_variants import VariantVerdicts, choose_variant
from synthgen.scene.spec import CameraSpec, LightSpec, MaterialSpec, ObjectSpec, RenderResult, SceneSpec

__all__ = [
    "CameraGeometry",
    "MitsubaRenderer",
    "camera_geometry",
    "mesh_arrays",
    "perspective_sensor",
    "smooth_normals",
]

NEAR_CLIP = 1e-3  # metres, as synthgen.core.silhouette.NEAR_PLANE
MAX_DEPTH = 6  # path length; deeper bounces add little to small objects in open space


@dataclass(frozen=True)
class CameraGeometry:
    """An OpenCV pinhole as Mitsuba's `perspective` sensor.

    Attributes:
        fov_x_deg: horizontal field of view (fov_axis "x"), degrees.
        principal_point_offset: (x, y) for principal_point_offset_x / _y, fractions of
            the film's width and height.
        sensor_to_world: (4, 4) Mitsuba camera frame (looks along +z, +x left, +y up in
            the image) -> world.
        world_from_opencv: (3, 3) OpenCV camera frame -> Mitsuba world (diag(1, fy/fx, 1)).
    """

    fov_x_deg: float
    principal_point_offset: tuple[float, float]
    sensor_to_world: np.ndarray
    world_from_opencv: np.ndarray


def camera_geometry(camera: CameraSpec) -> CameraGeometry:
    """The one conversion between the OpenCV camera and Mitsuba's camera and world.

    Checked by rendering (tests/test_render_mitsuba.py): a ray through film position
    (i + 0.5, j + 0.5) is OpenCV pixel (u, v) = (i, j); a positive principal_point_offset
    moves the principal point left / up by that fraction of the film; Mitsuba's camera
    frame is OpenCV's turned 180 degrees about z. Mitsuba's pixels are square, so for
    fx != fy the world is OpenCV's stretched along y by fy / fx: projections (ids, masks)
    and z are exact, shading is that of the stretched scene (negligible for fx ~ fy).

    Raises:
        ValueError: when K is not a pinhole without skew.
    """
    K = check_intrinsics(camera.K_array, "camera.K")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w, h = camera.width, camera.height
    fov_x = math.degrees(2.0 * math.atan(w / (2.0 * fx)))
    offset = ((w / 2 - 0.5 - cx) / w, (h / 2 - 0.5 - cy) / h)
    to_world = np.diag([-1.0, -1.0, 1.0, 1.0])
    return CameraGeometry(fov_x, offset, to_world, np.diag([1.0, fy / fx, 1.0]))


@dataclass(frozen=True)
class _MeshData:
    """A mesh folder read once: geometry, smooth normals and a colour palette, model frame.

    The colour source (texture texels, else vertex colours) is stored as a palette of its
    distinct sRGB colours and an index into it, so that a material's HSV jitter touches
    each distinct colour once (the die's 768x512 texture has about 700).
    """

    path: Path
    vertices: np.ndarray  # (n, 3) float64, metres
    normals: np.ndarray  # (n, 3) float64, unit, area-weighted over welded positions
    faces: np.ndarray  # (m, 3) uint32
    texcoords: np.ndarray | None  # (n, 2) float32, Mitsuba's convention (v = 0 at the texture's top row)
    textured: bool  # colour from a texture (else from vertex colours)
    color_shape: tuple[int, ...]  # (H, W, 3) texture or (n, 3) vertex colours
    palette: np.ndarray  # (k, 3) uint8 sRGB, distinct colours
    palette_index: np.ndarray  # (H * W,) or (n,) int64 into palette
    color_linear: np.ndarray  # color_shape float32, linear, un-jittered


_mesh_cache: dict[Path, _MeshData] = {}
_GREY_SRGB = 180  # colour of a mesh with neither texture nor vertex colours (AssetMesh.vertex_rgb)


def perspective_sensor(mi: Any, geo: CameraGeometry, to_world: np.ndarray) -> dict[str, Any]:
    """A Mitsuba perspective sensor dict (no film, no sampler) for a camera's geometry, placed by `to_world` (4x4)."""
    return {
        "type": "perspective",
        "fov": geo.fov_x_deg,
        "fov_axis": "x",
        "principal_point_offset_x": geo.principal_point_offset[0],
        "principal_point_offset_y": geo.principal_point_offset[1],
        "near_clip": NEAR_CLIP,
        "to_world": mi.ScalarTransform4f(np.asarray(to_world).tolist()),
    }


def mesh_arrays(
    positions: np.ndarray, faces: np.ndarray, normals: np.ndarray, texcoords: np.ndarray | None
) -> dict[str, np.ndarray]:
    """The flat buffers `MitsubaRenderer.new_mesh` takes: float32 positions and normals, the faces, texcoords if any."""
    arrays = {
        "vertex_positions": positions.astype(np.float32).ravel(),
        "faces": faces.ravel(),
        "vertex_normals": normals.astype(np.float32).ravel(),
    }
    if texcoords is not None:
        arrays["vertex_texcoords"] = texcoords.ravel()
    return arrays


def smooth_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals; vertices split along UV seams share one normal."""
    key = np.round(vertices / 1e-9).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    corners = vertices[faces]
    face_n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    acc = np.zeros((inverse.max() + 1, 3))
    for i in range(3):
        np.add.at(acc, inverse[faces[:, i]], face_n)
    acc /= np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-30)
    return acc[inverse]


def _load_mesh(folder: str, where: str) -> _MeshData:
    """The mesh of `folder`, read once per process.

    Raises:
        FileNotFoundError: naming the object (`where`) and the missing file.
    """
    path = (Path(folder) / "mesh.ply").resolve()
    if path not in _mesh_cache:
        if not path.is_file():
            raise FileNotFoundError(f"mitsuba: {where}: mesh file {path} does not exist")
        try:
            mesh = load_asset_mesh(path)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"mitsuba: {where}: {exc}") from exc
        texcoords = None
        if mesh.uv is not None:
            texcoords = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], axis=1).astype(np.float32)
        textured = mesh.texture is not None and texcoords is not None
        if textured:
            colors = mesh.texture
        elif mesh.vertex_colors is not None:
            colors = mesh.vertex_colors
        else:
            colors = np.full((len(mesh.vertices), 3), _GREY_SRGB, dtype=np.uint8)
        palette, index = _palette(colors.reshape(-1, 3))
        _mesh_cache[path] = _MeshData(
            path=path,
            vertices=mesh.vertices,
            normals=smooth_normals(mesh.vertices, mesh.faces),
            faces=mesh.faces.astype(np.uint32),
            texcoords=texcoords,
            textured=textured,
            color_shape=colors.shape,
            palette=palette,
            palette_index=index,
            color_linear=srgb_to_linear(palette / 255.0)[index].reshape(colors.shape),
        )
    return _mesh_cache[path]


def _palette(colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(palette, index) of (n, 3) uint8 colours: the distinct colours in lexicographic order
    and each colour's row in it, as np.unique(axis=0, return_inverse=True) gives them.

    Each colour is packed into one uint32 first: np.unique on rows sorts a structured view,
    0.86 s for a die's 768x512 texture here, against 0.07 s for the packed codes.
    """
    c = colors.astype(np.uint32)
    codes, index = np.unique((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2], return_inverse=True)
    palette = np.stack([codes >> 16, (codes >> 8) & 255, codes & 255], axis=1).astype(colors.dtype)
    return palette, index.reshape(-1)


def _base_color_linear(data: _MeshData, m: MaterialSpec) -> np.ndarray:
    """Linear RGB texture (H, W, 3) or vertex colours (n, 3) after the material's HSV jitter
    (synthgen.core.colour.adjust_hsv on the sRGB-encoded palette, then decoded)."""
    if m.hue_shift % 1.0 == 0.0 and m.saturation_scale == 1.0 and m.value_scale == 1.0:
        return data.color_linear
    jittered = srgb_to_linear(adjust_hsv(data.palette / 255.0, m.hue_shift, m.saturation_scale, m.value_scale))
    # np.take on the contiguous float32 palette: about 3x faster than fancy indexing.
    return np.take(jittered, data.palette_index, axis=0).reshape(data.color_shape)


def _empty_ids_depth(cam: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint16 ids and float32 depth, all 0 (no object)."""
    return np.zeros((cam.height, cam.width), dtype=np.uint16), np.zeros((cam.height, cam.width), dtype=np.float32)


def posed_normals(normals: np.ndarray, R: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Model-frame normals (n, 3) rotated by R into the (diagonal) world: the inverse
    transpose of A = world R, which on row vectors is n @ A^-1 = n @ R^T world^-1."""
    posed = (normals @ R.T) / np.diag(world)
    return posed / np.maximum(np.linalg.norm(posed, axis=1, keepdims=True), 1e-30)


def _sphere_may_be_seen(center: np.ndarray, radius: float, camera: CameraSpec) -> bool:
    """False when a sphere (OpenCV frame) lies wholly outside the image's view frustum."""
    K = camera.K_array
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w, h = camera.width, camera.height
    # Inward normals of the frustum's planes through the eye (image edges at -0.5 and
    # size - 0.5 px), and of the plane z = 0.
    planes = np.array(
        [[fx, 0, cx + 0.5], [-fx, 0, w - 0.5 - cx], [0, fy, cy + 0.5], [0, -fy, h - 0.5 - cy], [0, 0, 1.0]]
    )
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    return bool(np.all(planes @ center >= -radius))


def _light_parameters(light: LightSpec, camera: CameraSpec, world: np.ndarray) -> tuple[str, dict[str, Any]]:
    """("point", {position, intensity}) or ("sphere", {center, radius, radiance}), world frame.

    A sphere emitter when the sphere cannot be seen by the camera, else a point light (a
    seen emitter would enter the image and its alpha; Blender's lights are unseen). Both
    emit the light's power: a point's intensity P / 4 pi (W/sr), a sphere's radiance
    P / (4 pi * pi r^2).
    """
    center = np.asarray(light.position, dtype=np.float64)
    intensity = light.power_w / (4.0 * math.pi) * np.asarray(light.color, dtype=np.float64)  # W/sr
    position = (world @ center).tolist()
    r = float(light.radius_m)
    if r > 0 and not _sphere_may_be_seen(center, r, camera):
        return "sphere", {"center": position, "radius": r, "radiance": (intensity / (math.pi * r * r)).tolist()}
    return "point", {"position": position, "intensity": intensity.tolist()}


def _light_dict(kind: str, values: dict[str, Any], sampling_weight: float = 1.0) -> dict[str, Any]:
    """The Mitsuba dict of a light from `_light_parameters` (or `_dormant_values`)."""
    if kind == "sphere":
        return {
            "type": "sphere",
            "center": values["center"],
            "radius": values["radius"],
            "emitter": {"type": "area", "sampling_weight": sampling_weight,
                        "radiance": {"type": "rgb", "value": values["radiance"]}},
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
        }  # fmt: skip
    return {"type": "point", "position": values["position"], "sampling_weight": sampling_weight,
            "intensity": {"type": "rgb", "value": values["intensity"]}}  # fmt: skip


class MitsubaRenderer:
    """Render SceneSpecs with Mitsuba 3 (see the module docstring for what comes out).

    One per process: Mitsuba's variant is process-wide, and meshes are cached per process.
    In JIT variants the meshes are kept across images (_MeshPool: per mesh file, copies
    with their own BSDF and texture, posed through mi.traverse) and the scene is assembled
    from the copies an image uses and kept emitters in a fixed layout; drjit reuses the
    compiled kernels from image to image and, their code being the same, from process to
    process through its disk cache,
    and what remains per image is the upload of what changed and Mitsuba's BVH build of
    the shapes in view. Scalar variants build every mesh anew per image. Sensors and
    integrators are built once.
    """

    name = "mitsuba"

    def __init__(self, variant: str | None = None, verdicts: VariantVerdicts | None = None):
        """Pick the variant (`variant`, $SYNTHGEN_MITSUBA_VARIANT, or the fastest that works).

        Args:
            variant: a Mitsuba variant name; None for the environment's or the automatic choice.
            verdicts: the JIT variants' probe verdicts, found by the process that started this
                one (synthgen.render.mitsuba_variants): those variants are not probed again.

        Raises:
            RenderError: when the variant asked for is not available or does not work.
        """
        import mitsuba as mi

        self.variant = choose_variant(variant, verdicts)
        try:
            mi.set_variant(self.variant)
        except Exception as exc:  # any failure here is the backend's
            raise RenderError(f"mitsuba: cannot set variant {self.variant!r}: {exc}") from exc
        self._mi = mi
        # JIT variants name the shape hit by its registry id (shape_index AOV); scalar ones
        # by pointer bits, useless as a float, so there the id pass uses one merged mesh.
        self._jit = not self.variant.startswith("scalar_")
        self._sensors: dict[tuple[Any, ...], tuple[Any, Any]] = {}  # camera -> (RGB, exact) sensors
        self._integrators: tuple[Any, Any] | None = None  # (path, aov)
        self._pool: _MeshPool | None = None  # the JIT variants' meshes, kept across images
        self._timings: dict[str, float] = {}  # the last render's phases, for RenderResult.info

    @property
    def mi(self) -> Any:
        """The mitsuba module with this renderer's variant set (for code that builds its own scenes)."""
        return self._mi

    def close(self) -> None:
        """Drop this renderer's Mitsuba objects (the numpy mesh cache is per process)."""
        self._sensors.clear()
        self._integrators = None
        self._pool = None

    # ---------------------------------------------------------------- scene parts

    def new_mesh(
        self, name: str, arrays: dict[str, Any], bsdf: Any = None, vertex_color: np.ndarray | None = None
    ) -> Any:
        """A Mitsuba mesh from flat numpy buffers: vertex_positions, faces, optional
        vertex_normals and vertex_texcoords; `vertex_color` (n, 3) linear RGB becomes the
        "vertex_color" attribute."""
        mi = self._mi
        props = mi.Properties()
        if bsdf is not None:
            props["bsdf"] = bsdf
        n_vertices = len(arrays["vertex_positions"]) // 3
        n_faces = len(arrays["faces"]) // 3
        mesh = mi.Mesh(
            name,
            n_vertices,
            n_faces,
            props=props,
            has_vertex_normals="vertex_normals" in arrays,
            has_vertex_texcoords="vertex_texcoords" in arrays,
        )
        params = mi.traverse(mesh)
        # The buffer types differ per variant (drjit.llvm.ad.Float, drjit.scalar.ArrayXf, ...).
        floats, uints = type(params["vertex_positions"]), type(params["faces"])
        for key, value in arrays.items():
            params[key] = (uints if key == "faces" else floats)(value)
        params.update()
        if vertex_color is not None:
            # A numpy buffer, not a drjit Float: add_attribute copies a JIT array one element
            # per kernel (30,000 memcpy kernels, 0.2 s, for a toy's 10,002 vertices).
            mesh.add_attribute("vertex_color", 3, np.ascontiguousarray(vertex_color, dtype=np.float32).ravel())
        return mesh

    def object_bsdf(self, data: _MeshData, color: np.ndarray, material: MaterialSpec) -> Any:
        """A principled BSDF whose base colour is `color` (linear RGB): a raw bitmap for a
        textured mesh, else the mesh's "vertex_color" attribute."""
        mi = self._mi
        if data.textured:
            base = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(color)), "raw": True}
        else:
            base = {"type": "mesh_attribute", "name": "vertex_color"}
        return mi.load_dict(
            {
                "type": "principled",
                "base_color": base,
                "roughness": float(material.roughness),
                "specular": float(material.specular),
            }
        )

    def _object_mesh(self, k: int, obj: ObjectSpec, data: _MeshData, world: np.ndarray, positions: np.ndarray) -> Any:
        """Object k's mesh with its principled BSDF, posed: `positions` (n, 3) are
        world @ (R x_model + t), `world` the diagonal CameraGeometry.world_from_opencv.

        Posed in numpy rather than as a shapegroup instance: Mitsuba 3.9.1 reads garbage
        vertex-colour attributes on instanced meshes (llvm_ad_rgb) and segfaults
        path-tracing instances (scalar_rgb); instancing also bought no speed here.
        """
        color = _base_color_linear(data, obj.material)
        bsdf = self.object_bsdf(data, color, obj.material)
        arrays = mesh_arrays(positions, data.faces, posed_normals(data.normals, obj.R_array, world), data.texcoords)
        return self.new_mesh(f"object_{k}", arrays, bsdf, vertex_color=None if data.textured else color)

    def _sensor_pair(self, cam: CameraSpec, geo: CameraGeometry, key: tuple[Any, ...]) -> tuple[Any, Any]:
        """(RGB sensor, exact sensor) for a camera, built once per `key`: the RGB one
        samples pixels uniformly and filters (Gaussian); the exact one shoots one ray
        through each pixel centre into a box-filtered film."""
        if key not in self._sensors:
            mi = self._mi
            if len(self._sensors) > 16:
                self._sensors.clear()
            pair = []
            for exact in (False, True):
                film: dict[str, Any] = {
                    "type": "hdrfilm",
                    "width": cam.width,
                    "height": cam.height,
                    "pixel_format": "rgba",
                    "component_format": "float32",
                }
                if exact:
                    film["rfilter"] = {"type": "box"}
                    sampler = {"type": "stratified", "sample_count": 1, "jitter": False}
                else:
                    sampler = {"type": "independent", "sample_count": 1}
                sensor = {
                    **perspective_sensor(mi, geo, geo.sensor_to_world),
                    "film": film,
                    "sampler": sampler,
                }
                pair.append(mi.load_dict(sensor))
            self._sensors[key] = (pair[0], pair[1])
        return self._sensors[key]

    def _integrator_pair(self) -> tuple[Any, Any]:
        if self._integrators is None:
            mi = self._mi
            ids = "s:shape_index" if self._jit else "i:prim_index"
            self._integrators = (
                mi.load_dict({"type": "path", "max_depth": MAX_DEPTH, "hide_emitters": True}),
                mi.load_dict({"type": "aov", "aovs": f"p:position,{ids}"}),
            )
        return self._integrators

    # ---------------------------------------------------------------------- render

    def render(self, spec: SceneSpec) -> RenderResult:
        """Render one SceneSpec.

        Raises:
            FileNotFoundError: a mesh folder has no mesh.ply, or its texture is missing.
            ValueError: a malformed camera, samples < 1, or instance ids not 1..n in order.
            RenderError: Mitsuba failed (the message names the variant and the cause).
        """
        start = time.perf_counter()
        mi = self._mi
        cam = spec.camera
        geo = camera_geometry(cam)
        datas = []
        for k, obj in enumerate(spec.objects):
            if obj.instance_id != k + 1:
                raise ValueError(f"objects[{k}].instance_id: {obj.instance_id} (expected {k + 1}, 1..n in order)")
            datas.append(_load_mesh(obj.mesh_folder, f"objects[{k}] ({obj.class_name!r})"))
        spp = int(spec.render.samples)
        if spp < 1:
            raise ValueError(f"render.samples: {spp} (expected >= 1)")
        self._timings: dict[str, float] = {}
        try:
            if mi.variant() != self.variant:
                mi.set_variant(self.variant)
            rgba, ids, depth, render_s = self._render_passes(spec, datas, geo, spp)
        except Exception as exc:  # Mitsuba raises plain RuntimeError, TypeError, ...
            raise RenderError(f"mitsuba ({self.variant}): render failed: {type(exc).__name__}: {exc}") from exc
        h, w = cam.height, cam.width
        if rgba.shape != (h, w, 4) or not np.isfinite(rgba).all():
            raise RenderError(f"mitsuba ({self.variant}): RGB pass gave shape {rgba.shape} or non-finite values")
        alpha = np.clip(rgba[..., 3], 0.0, 1.0)
        if ids.any() and not alpha.any():
            raise RenderError(f"mitsuba ({self.variant}): RGB pass is empty where the id pass sees objects")
        return RenderResult(
            rgb=np.ascontiguousarray(rgba[..., :3]),
            alpha=np.ascontiguousarray(alpha),
            instance_ids=ids,
            depth=depth,
            renderer=self.name,
            info={
                "renderer": self.name,
                "mitsuba_version": mi.__version__,
                "variant": self.variant,
                "samples": spp,
                "render_seconds": render_s,
                "total_seconds": time.perf_counter() - start,
                **self._timings,
            },
        )

    def _render_passes(
        self, spec: SceneSpec, datas: list[_MeshData], geo: CameraGeometry, spp: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(H, W, 4) float32 RGBA, (H, W) uint16 ids, (H, W) float32 depth, seconds in mi.render."""
        if self._jit:
            return self._render_kept(spec, datas, geo, spp)
        return self._render_rebuilt(spec, datas, geo, spp)

    def _render_kept(
        self, spec: SceneSpec, datas: list[_MeshData], geo: CameraGeometry, spp: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The JIT path: kept mesh copies posed through mi.traverse (_MeshPool), one scene of
        them and the image's lights, and one kept sensor pair per film size whose
        intrinsics are updated per image. Both passes run on that scene."""
        cam = spec.camera
        world = geo.world_from_opencv
        lights = [_light_parameters(light, cam, world) for light in spec.lights]
        t0 = time.perf_counter()
        if self._pool is None:
            self._pool = _MeshPool(self)
        scene, shape_ids = self._pool.scene(spec, datas, world, lights)
        rgb_sensor, exact_sensor = self._kept_sensors(cam, geo)
        self._timings["scene_update_seconds"] = time.perf_counter() - t0
        rgba, render_s = self._rgb_pass(scene, rgb_sensor, spec, spp)
        if not datas:
            return rgba, *_empty_ids_depth(cam), render_s
        z, index, hit, id_s = self._id_pass(scene, exact_sensor, cam)
        self._timings["id_pass_seconds"] = id_s
        render_s += id_s
        # Shape id -> instance id through a lookup table (registry ids are small integers).
        lookup = np.zeros(max(shape_ids) + 2, dtype=np.uint16)
        lookup[shape_ids] = np.arange(1, len(shape_ids) + 1)
        ids = np.where(hit, lookup[np.clip(index, 0, len(lookup) - 1)], 0).astype(np.uint16)
        return rgba, ids, np.where(ids > 0, z, 0).astype(np.float32), render_s

    def _rgb_pass(self, scene: Any, sensor: Any, spec: SceneSpec, spp: int) -> tuple[np.ndarray, float]:
        """(H, W, 4) float32 RGBA of the path tracer, seeded by the spec's seed path, and its seconds."""
        path, _ = self._integrator_pair()
        seed = int(np.random.SeedSequence(list(spec.seed_path)).generate_state(1)[0])
        t0 = time.perf_counter()
        rgba = np.array(self._mi.render(scene, sensor=sensor, integrator=path, spp=spp, seed=seed), np.float32)
        return rgba, time.perf_counter() - t0

    def _id_pass(self, scene: Any, sensor: Any, cam: CameraSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The exact pass: z (H, W), the id AOV as integers (H, W), which pixels hit, seconds."""
        _, aov = self._integrator_pair()
        t0 = time.perf_counter()
        out = np.array(self._mi.render(scene, sensor=sensor, integrator=aov, spp=1), np.float32)
        seconds = time.perf_counter() - t0
        if out.shape != (cam.height, cam.width, 4):
            raise RuntimeError(f"id pass gave shape {out.shape}, expected ({cam.height}, {cam.width}, 4)")
        z, index = out[..., 2], np.rint(out[..., 3]).astype(np.int64)
        return z, index, z > 0, seconds  # a miss reads as position 0; every hit lies beyond the near clip

    def _kept_sensors(self, cam: CameraSpec, geo: CameraGeometry) -> tuple[Any, Any]:
        """The (RGB, exact) sensor pair for this film size, its intrinsics set to `geo`
        through mi.traverse (fov and principal point are not compiled into the kernels)."""
        pair = self._sensor_pair(cam, geo, (cam.width, cam.height))
        for sensor in pair:
            params = self._mi.traverse(sensor)
            params["x_fov"] = geo.fov_x_deg
            params["principal_point_offset_x"] = geo.principal_point_offset[0]
            params["principal_point_offset_y"] = geo.principal_point_offset[1]
            params.update()
        return pair

    def _render_rebuilt(
        self, spec: SceneSpec, datas: list[_MeshData], geo: CameraGeometry, spp: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The scalar path: the scene built from a dict for this image; the id pass runs
        on one mesh merging every object, whose prim_index is a global triangle index."""
        mi = self._mi
        cam = spec.camera
        world = geo.world_from_opencv
        rgb_sensor, exact_sensor = self._sensor_pair(cam, geo, (cam.width, cam.height, tuple(cam.K)))
        scene: dict[str, Any] = {"type": "scene"}
        if spec.ambient > 0:
            scene["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": float(spec.ambient)}}
        for i, light in enumerate(spec.lights):
            scene[f"light_{i}"] = _light_dict(*_light_parameters(light, cam, world))
        positions = []
        for k, (obj, data) in enumerate(zip(spec.objects, datas, strict=True)):
            positions.append(data.vertices @ (world @ obj.R_array).T + world @ obj.t_array)
            scene[f"object_{k}"] = self._object_mesh(k + 1, obj, data, world, positions[-1])
        rgba, render_s = self._rgb_pass(mi.load_dict(scene), rgb_sensor, spec, spp)
        ids, depth = _empty_ids_depth(cam)
        if not datas:
            return rgba, ids, depth, render_s
        starts = np.cumsum([0] + [len(d.vertices) for d in datas[:-1]], dtype=np.uint32)
        faces = [d.faces + start for d, start in zip(datas, starts, strict=True)]
        merged = self.new_mesh(
            "all_objects",
            {"vertex_positions": np.concatenate(positions).astype(np.float32).ravel(),
             "faces": np.concatenate(faces).ravel()},
        )  # fmt: skip
        id_scene = mi.load_dict({"type": "scene", "objects": merged})
        face_to_instance = np.repeat(np.arange(1, len(datas) + 1, dtype=np.uint16), [len(d.faces) for d in datas])
        z, index, hit, id_s = self._id_pass(id_scene, exact_sensor, cam)
        render_s += id_s
        ids[hit] = face_to_instance[np.clip(index[hit], 0, len(face_to_instance) - 1)]
        seen = ids > 0
        depth[seen] = z[seen]
        return rgba, ids, depth, render_s

    def _registry_id(self, mesh: Any) -> int:
        """A shape's id in Mitsuba's JIT registry: what the shape_index AOV reports."""
        import drjit as dr

        shape_id = int(dr.reinterpret_array(self._mi.UInt32, self._mi.ShapePtr(mesh))[0])
        if shape_id >= 2**24:  # the AOV carries it as a float32
            raise RuntimeError(f"shape registry id {shape_id} is not exact in float32")
        return shape_id


_DORMANT_AT = (0.0, 0.0, -10.0)  # OpenCV camera frame: 10 m behind the camera, where no camera ray goes
_DORMANT_RADIUS = 1e-3  # metres: a sphere slot no image uses
_EMITTER_SLOTS = 3  # point and sphere slots each to start with: lighting.count's default maximum


def _dormant_values(kind: str, position: list[float]) -> dict[str, Any]:
    """`_light_parameters`' values of a light of `kind` that emits nothing, at `position`."""
    if kind == "point":
        return {"position": position, "intensity": 0.0}
    return {"center": position, "radius": _DORMANT_RADIUS, "radiance": 0.0}


class _MeshPool:
    """Posed meshes kept across images: per mesh file, as many copies as one image has needed.

    A copy is a Mitsuba mesh with its own principled BSDF and texture, made once. Per image
    each object takes a copy of its mesh and updates it through mi.traverse: vertex
    positions and normals, the colour (re-uploaded only when its jitter changed), roughness
    and specular. The scene is then assembled from the copies this image uses and the kept
    emitters (`_emitters`: the ambient and fixed point and sphere slots, set through
    mi.traverse, the unused ones dormant): Mitsuba rebuilds the whole BVH (Embree, high
    quality) whenever any shape changes, so copies left in the scene, even parked out of
    view, would cost BVH time on every image (a measured 0.1-0.2 s per image for three
    unused toy meshes), while a dormant sphere costs one primitive.
    """

    def __init__(self, renderer: MitsubaRenderer):
        self._renderer = renderer
        self._mi = renderer.mi
        self.copies: dict[Path, list[tuple[Any, Any, int]]] = {}  # path -> [(mesh, params, registry id)]
        self._light_slots: dict[str, list[tuple[Any, Any]]] = {"point": [], "sphere": []}  # kind -> [(emitter, params)]
        self._ambient: tuple[Any, Any] | None = None
        self._held: dict[int, Any] = {}  # id(mesh) -> (jitter, roughness, specular) it holds

    def capacity(self) -> dict[Path, int]:
        """Copies made per mesh file."""
        return {p: len(c) for p, c in self.copies.items()}

    def _copy(self, data: _MeshData, j: int) -> tuple[Any, Any, int]:
        """Copy j of `data`'s mesh, made on first use."""
        copies = self.copies.setdefault(data.path, [])
        while len(copies) <= j:
            r = self._renderer
            bsdf = r.object_bsdf(data, data.color_linear, MaterialSpec())
            arrays = mesh_arrays(data.vertices, data.faces, data.normals, data.texcoords)
            mesh = r.new_mesh(f"{data.path.parent.name}_{len(copies)}", arrays, bsdf,
                              vertex_color=None if data.textured else data.color_linear)  # fmt: skip
            copies.append((mesh, self._mi.traverse(mesh), r._registry_id(mesh)))
            self._held[id(mesh)] = ((0.0, 1.0, 1.0), None, None)  # un-jittered colour
        return copies[j]

    def scene(self, spec: SceneSpec, datas: list[_MeshData], world: np.ndarray,
              lights: list[tuple[str, dict[str, Any]]]) -> tuple[Any, list[int]]:  # fmt: skip
        """The scene of `spec` (its objects posed in their copies, its lights and ambient)
        and each object's shape registry id (what the id pass reports)."""
        scene: dict[str, Any] = {"type": "scene", **self._emitters(spec.ambient, lights, world)}
        taken: dict[Path, int] = {}
        shape_ids = []
        for k, (obj, data) in enumerate(zip(spec.objects, datas, strict=True)):
            j = taken.get(data.path, 0)
            taken[data.path] = j + 1
            mesh, params, shape_id = self._copy(data, j)
            self._pose(mesh, params, obj, data, world)
            scene[f"object_{k}"] = mesh
            shape_ids.append(shape_id)
        return self._mi.load_dict(scene), shape_ids

    def _emitters(self, ambient: float, lights: list[tuple[str, dict[str, Any]]], world: np.ndarray) -> dict[str, Any]:
        """The image's emitters: kept objects in a fixed layout, set through mi.traverse.

        The ambient, then the point-light slots, then the sphere-light slots; a slot the
        image does not use is dormant (sampling weight 0, so the emitter choice never
        takes it, and nothing emitted; a dormant sphere is parked behind the camera). A
        kind's slots are made when an image first uses that kind.
        drjit's path kernel depends on which emitter objects a scene holds: built anew per
        image, each new mix of lights (two points and a sphere, no ambient, ...) and each
        shift of the emitters' registry ids was a new kernel, compiled in about 0.5 s
        (four or five of the first twelve dice images of a process, whatever drjit's disk
        cache held). Kept, they are one layout per set of kinds seen (a new kind, or a
        kind needing more slots than it has, is one new layout); a kind starts with
        _EMITTER_SLOTS slots.
        """
        mi = self._mi
        by_kind: dict[str, list[dict[str, Any]]] = {"point": [], "sphere": []}
        for kind, values in lights:
            by_kind[kind].append(values)
        if self._ambient is None:
            self._ambient = self._kept({"type": "constant", "radiance": {"type": "rgb", "value": 0.0}})
        emitter, params = self._ambient
        params["radiance.value"] = mi.Color3f(float(max(ambient, 0.0)))
        params["sampling_weight"] = 1.0 if ambient > 0 else 0.0
        params.update()
        out: dict[str, Any] = {"ambient": emitter}
        behind = (world @ np.array(_DORMANT_AT)).tolist()
        for kind, used in by_kind.items():
            slots = self._light_slots[kind]
            dormant = _dormant_values(kind, behind)
            # A kind gets its slots when an image first uses it: a kind's code enters the
            # path kernel (about 3% more operations for point lights beside spheres), so a
            # scene whose lights are all spheres never carries point-light slots.
            while (used or slots) and len(slots) < max(_EMITTER_SLOTS, len(used)):
                slots.append(self._kept(_light_dict(kind, dormant, sampling_weight=0.0)))
            for j, (emitter, params) in enumerate(slots):
                values, weight = (used[j], 1.0) if j < len(used) else (dormant, 0.0)
                if kind == "point":
                    params["position"] = mi.Point3f(values["position"])
                    params["intensity.value"] = mi.Color3f(values["intensity"])
                    params["sampling_weight"] = weight
                else:
                    params["to_world"] = mi.ScalarTransform4f().translate(values["center"]).scale(values["radius"])
                    params["emitter.radiance.value"] = mi.Color3f(values["radiance"])
                    params["emitter.sampling_weight"] = weight
                params.update()
                out[f"{kind}_light_{j}"] = emitter
        return out

    def _kept(self, description: dict[str, Any]) -> tuple[Any, Any]:
        """A Mitsuba object kept across images, and its parameters (mi.traverse)."""
        obj = self._mi.load_dict(description)
        return obj, self._mi.traverse(obj)

    def _pose(self, mesh: Any, params: Any, obj: ObjectSpec, data: _MeshData, world: np.ndarray) -> None:
        floats = type(params["vertex_positions"])
        positions = data.vertices @ (world @ obj.R_array).T + world @ obj.t_array
        params["vertex_positions"] = floats(positions.astype(np.float32).ravel())
        params["vertex_normals"] = floats(posed_normals(data.normals, obj.R_array, world).astype(np.float32).ravel())
        m = obj.material
        jitter, roughness, specular = self._held[id(mesh)]
        if jitter != (m.hue_shift, m.saturation_scale, m.value_scale):
            color = _base_color_linear(data, m)
            if data.textured:
                params["bsdf.base_color.data"] = self._mi.TensorXf(np.ascontiguousarray(color))
            else:
                params["vertex_color"] = floats(color.astype(np.float32).ravel())
        if (roughness, specular) != (m.roughness, m.specular):
            params["bsdf.roughness.value"] = float(m.roughness)
            params["bsdf.specular"] = float(m.specular)
        self._held[id(mesh)] = ((m.hue_shift, m.saturation_scale, m.value_scale), m.roughness, m.specular)
        params.update()
