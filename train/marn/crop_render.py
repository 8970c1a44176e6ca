"""The object alone at a pose, rendered into an S x S crop with Mitsuba 3 (for the refiner's render-vs-image input).

`CropRenderer` renders one class of a BOP models folder (obj_XXXXXX.ply in millimetres, its
texture beside it, as `synthgen render` writes DIR/models) at (R, t) through the crop intrinsics
K_crop (train.marn.crop_window), on a black background. It reuses synthgen's Mitsuba backend
(synthgen.render.mitsuba: the variant choice, the OpenCV -> Mitsuba camera, mesh buffers and smooth
normals) with settings for speed: the `direct` integrator, `DEFAULT_SPP` samples, a box pixel
filter (a sharp silhouette, as the bilinear image crop), a constant ambient light plus one point
light placed relative to the camera and the object (so the object reads the same at any depth).

What is cached per class (and per process): the mesh, its texture as a Mitsuba BSDF, and a scene
holding the mesh in its model frame. A crop then moves only the camera and the light (the scene
and its BVH stay as built), which Mitsuba allows for a rigid camera: K_crop with f_x = f_y (any
crop of an image with square pixels). For f_x != f_y Mitsuba's world is the camera frame stretched
along y (synthgen.render.mitsuba.camera_geometry), so the mesh is posed and the scene rebuilt per
crop, as it is with `cache_scenes=False` (the benchmark's baseline).

Mitsuba (like bpy) is not thread-safe and its variant is process-wide: one renderer per process.
`CropRenderPool` runs `workers` renderers in spawned processes; `submit` returns a Future, so
crops render while the trainer steps. Workers are daemons, exit on `close()` and, should the
parent die without closing, notice it within `PARENT_CHECK_S` and exit.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.colour import linear_to_srgb, srgb_to_linear
from synthgen.dataset.bop_io import MM_PER_M
from synthgen.render.base import RenderError
from synthgen.scene.spec import CameraSpec, MaterialSpec

__all__ = [
    "AMBIENT_RADIANCE",
    "DEFAULT_SPP",
    "LIGHT_IRRADIANCE",
    "LIGHT_OFFSET",
    "CropRender",
    "CropRenderPool",
    "CropRenderer",
    "CropRequest",
]

DEFAULT_SPP = 4
AMBIENT_RADIANCE = 0.3  # constant environment, linear RGB
# The point light sits at LIGHT_OFFSET * t_z in the camera frame (up and left of the camera), its
# intensity scaled so that the irradiance at the object's origin is LIGHT_IRRADIANCE at any distance.
LIGHT_OFFSET = (-0.4, -0.6, 0.0)
LIGHT_IRRADIANCE = 1.5
SQUARE_PIXEL_TOL = 1e-9  # |f_x / f_y - 1| below this: the cached scene, moved camera
PARENT_CHECK_S = 1.0  # an idle worker checks this often whether its parent still lives
_CLOSE_TIMEOUT_S = 10.0
_GREY_SRGB = 180  # a mesh with neither texture nor vertex colours (as synthgen.render.mitsuba)
_MITSUBA_FROM_OPENCV = np.diag([-1.0, -1.0, 1.0, 1.0])  # camera_geometry's sensor_to_world


@dataclass(frozen=True)
class CropRequest:
    """One crop to render.

    Attributes:
        models_dir: the BOP models folder (obj_XXXXXX.ply in mm, textures beside them).
        obj_id: the BOP object id.
        R: (3, 3) rotation, model -> camera (OpenCV). t: (3,) translation, metres, z > 0.
        K_crop: (3, 3) the crop's intrinsics, pixels (train.marn.crop_window).
        size: S, the crop side in pixels.
        seed: the sampler's seed (the same request gives the same crop).
    """

    models_dir: str
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    K_crop: np.ndarray
    size: int
    seed: int = 0


@dataclass(frozen=True)
class CropRender:
    """A rendered crop.

    Attributes:
        rgb: (S, S, 3) float32 sRGB in [0, 1], black where the object is not.
        alpha: (S, S) float32 coverage of the object in [0, 1].
    """

    rgb: np.ndarray
    alpha: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(S, S) bool: pixels at least half covered by the object."""
        return self.alpha >= 0.5


@dataclass
class _ClassModel:
    """A class's mesh (metres, model frame) and its Mitsuba BSDF and cached scene."""

    vertices: np.ndarray  # (n, 3) float64
    normals: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) uint32
    texcoords: np.ndarray | None  # (n, 2) float32, Mitsuba's v
    vertex_color: np.ndarray | None  # (n, 3) linear RGB, untextured meshes
    bsdf: Any
    scene: Any = None  # the mesh in its model frame with both lights
    params: Any = None  # mi.traverse(scene)


def _light(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
    """(camera-frame position, intensity) of the point light for an object at (R, t)."""
    position = np.asarray(LIGHT_OFFSET) * t[2]
    distance = float(np.linalg.norm(position - t))
    return position, LIGHT_IRRADIANCE * distance * distance


def _check_request(req: CropRequest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, t, K) as float64 arrays; ValueError naming the field and the fix."""
    R = np.asarray(req.R, np.float64)
    t = np.asarray(req.t, np.float64).reshape(-1)
    K = np.asarray(req.K_crop, np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or K.shape != (3, 3):
        raise ValueError(f"CropRequest: R, t, K_crop must be (3, 3), (3,), (3, 3), got {R.shape}, {t.shape}, {K.shape}")
    if not t[2] > 0:
        raise ValueError(f"CropRequest.t: z = {t[2]} m (expected > 0, the object in front of the camera)")
    if int(req.size) < 1:
        raise ValueError(f"CropRequest.size: {req.size} (expected >= 1 pixel)")
    return R, t, K


class CropRenderer:
    """Render objects alone into crops (module docstring); one per process.

    Args:
        variant: a Mitsuba variant, else $SYNTHGEN_MITSUBA_VARIANT, else the fastest that works
            (synthgen.render.mitsuba_variants.choose_variant).
        spp: samples per pixel.
        cache_scenes: keep a scene per class and move the camera (True), or rebuild the scene
            for every crop (False: the baseline).

    Raises:
        RenderError: when the variant asked for is not available or does not work.
        ValueError: for spp < 1.
    """

    def __init__(self, variant: str | None = None, spp: int = DEFAULT_SPP, cache_scenes: bool = True):
        from synthgen.render.mitsuba import MitsubaRenderer

        if int(spp) < 1:
            raise ValueError(f"spp must be >= 1 sample per pixel, got {spp}")
        self._backend = MitsubaRenderer(variant)
        self._mi = self._backend.mi
        self.variant = self._backend.variant
        self.spp = int(spp)
        self.cache_scenes = bool(cache_scenes)
        self._models: dict[tuple[Path, int], _ClassModel] = {}
        self._integrator = self._mi.load_dict({"type": "direct", "hide_emitters": True})

    def close(self) -> None:
        """Drop the cached Mitsuba objects."""
        self._models.clear()
        self._backend.close()

    # ---------------------------------------------------------------- scene parts

    def _model(self, models_dir: str, obj_id: int) -> _ClassModel:
        """A class's mesh and BSDF, read once.

        Raises:
            FileNotFoundError: no obj_XXXXXX.ply (or its texture) in the folder, naming the path.
        """
        from synthgen.assets.mesh import load_asset_mesh
        from synthgen.render.mitsuba import smooth_normals

        key = (Path(models_dir).resolve(), int(obj_id))
        if key not in self._models:
            ply = key[0] / f"obj_{key[1]:06d}.ply"
            if not ply.is_file():
                raise FileNotFoundError(f"{ply}: missing (CropRequest.obj_id {obj_id} in models_dir {models_dir})")
            mesh = load_asset_mesh(ply)
            vertices = mesh.vertices / MM_PER_M
            texcoords = None
            if mesh.uv is not None:
                texcoords = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], axis=1).astype(np.float32)
            mi, vertex_color = self._mi, None
            if mesh.texture is not None and texcoords is not None:
                texture = srgb_to_linear(mesh.texture / 255.0).astype(np.float32)
                base = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(texture)), "raw": True}
            else:
                colors = mesh.vertex_colors
                if colors is None:
                    colors = np.full((len(vertices), 3), _GREY_SRGB, np.uint8)
                vertex_color = srgb_to_linear(colors / 255.0)
                base = {"type": "mesh_attribute", "name": "vertex_color"}
            material = MaterialSpec()
            bsdf = mi.load_dict(
                {
                    "type": "principled",
                    "base_color": base,
                    "roughness": float(material.roughness),
                    "specular": float(material.specular),
                }
            )
            self._models[key] = _ClassModel(
                vertices=vertices,
                normals=smooth_normals(vertices, mesh.faces),
                faces=mesh.faces.astype(np.uint32),
                texcoords=texcoords,
                vertex_color=vertex_color,
                bsdf=bsdf,
            )
        return self._models[key]

    def _mesh(self, model: _ClassModel, positions: np.ndarray, normals: np.ndarray) -> Any:
        from synthgen.render.mitsuba import mesh_arrays

        arrays = mesh_arrays(positions, model.faces, normals, model.texcoords)
        return self._backend.new_mesh("object", arrays, model.bsdf, vertex_color=model.vertex_color)

    def _scene(self, mesh: Any, light_position: np.ndarray, light_intensity: float) -> Any:
        return self._mi.load_dict(
            {
                "type": "scene",
                "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": AMBIENT_RADIANCE}},
                "light": {
                    "type": "point",
                    "position": light_position.tolist(),
                    "intensity": {"type": "rgb", "value": light_intensity},
                },
                "object": mesh,
            }
        )

    def _sensor(self, K: np.ndarray, size: int, to_world: np.ndarray) -> Any:
        from synthgen.render.mitsuba import camera_geometry, perspective_sensor

        geo = camera_geometry(CameraSpec(size, size, tuple(K.ravel().tolist())))
        return self._mi.load_dict(
            {
                **perspective_sensor(self._mi, geo, to_world),
                "film": {
                    "type": "hdrfilm",
                    "width": size,
                    "height": size,
                    "pixel_format": "rgba",
                    "component_format": "float32",
                    "rfilter": {"type": "box"},
                },
                "sampler": {"type": "independent", "sample_count": self.spp},
            }
        )

    # ---------------------------------------------------------------------- render

    def render(self, request: CropRequest) -> CropRender:
        """Render one crop.

        Raises:
            ValueError: malformed R, t, K_crop or size (naming the field).
            FileNotFoundError: the class's PLY or texture is missing.
            RenderError: Mitsuba failed (naming the variant and the cause).
        """
        R, t, K = _check_request(request)
        size = int(request.size)
        model = self._model(request.models_dir, request.obj_id)
        light_position, light_intensity = _light(R, t)
        mi = self._mi
        try:
            if mi.variant() != self.variant:
                mi.set_variant(self.variant)
            if self.cache_scenes and abs(K[0, 0] / K[1, 1] - 1.0) < SQUARE_PIXEL_TOL:
                scene = self._cached_scene(model)
                # The world is the model frame: the camera sits at the pose's inverse, the light
                # follows it.
                camera_to_model = np.eye(4)
                camera_to_model[:3, :3] = R.T
                camera_to_model[:3, 3] = -R.T @ t
                model.params["light.position"] = mi.Point3f(*(R.T @ (light_position - t)).tolist())
                model.params["light.intensity.value"] = mi.Color3f(light_intensity)
                model.params.update()
                sensor = self._sensor(K, size, camera_to_model @ _MITSUBA_FROM_OPENCV)
            else:
                scene, sensor = self._posed_scene(model, R, t, K, size, light_position, light_intensity)
            rgba = np.array(
                mi.render(scene, sensor=sensor, integrator=self._integrator, spp=self.spp, seed=int(request.seed)),
                np.float32,
            )
        except Exception as exc:  # Mitsuba raises plain RuntimeError, TypeError, ...
            raise RenderError(f"mitsuba ({self.variant}): crop render failed: {type(exc).__name__}: {exc}") from exc
        if rgba.shape != (size, size, 4) or not np.isfinite(rgba).all():
            raise RenderError(f"mitsuba ({self.variant}): crop render gave shape {rgba.shape} or non-finite values")
        rgb = linear_to_srgb(np.clip(rgba[..., :3], 0.0, 1.0)).astype(np.float32)
        return CropRender(rgb=np.ascontiguousarray(rgb), alpha=np.ascontiguousarray(np.clip(rgba[..., 3], 0.0, 1.0)))

    def render_many(self, requests: Sequence[CropRequest]) -> list[CropRender]:
        """`render` of each request, in order."""
        return [self.render(r) for r in requests]

    def _cached_scene(self, model: _ClassModel) -> Any:
        if model.scene is None:
            mesh = self._mesh(model, model.vertices, model.normals)
            model.scene = self._scene(mesh, np.zeros(3), 1.0)
            model.params = self._mi.traverse(model.scene)
        return model.scene

    def _posed_scene(
        self,
        model: _ClassModel,
        R: np.ndarray,
        t: np.ndarray,
        K: np.ndarray,
        size: int,
        light_position: np.ndarray,
        light_intensity: float,
    ) -> tuple[Any, Any]:
        """A scene with the mesh posed in Mitsuba's world (the camera frame stretched by fy / fx)."""
        world = np.diag([1.0, K[1, 1] / K[0, 0], 1.0])
        positions = model.vertices @ (world @ R).T + world @ t
        # normals take the inverse transpose of world R (world is diagonal)
        normals = (model.normals @ R.T) / np.diag(world)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
        scene = self._scene(self._mesh(model, positions, normals), world @ light_position, light_intensity)
        return scene, self._sensor(K, size, _MITSUBA_FROM_OPENCV)


# -------------------------------------------------------------------------- worker pool


def _worker_main(variant: str, spp: int, tasks: Any, results: Any, parent_pid: int) -> None:
    """A worker: render chunks of requests from `tasks` until None, or until the parent is gone."""
    try:
        renderer = CropRenderer(variant, spp)
    except Exception as exc:  # reported to the parent, which fails the pending futures
        results.put(("start-failed", None, None, f"{type(exc).__name__}: {exc}"))
        return
    while True:
        try:
            item = tasks.get(timeout=PARENT_CHECK_S)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return  # orphaned: the parent died without close()
            continue
        if item is None:
            renderer.close()
            return
        job, chunk, requests = item
        try:
            results.put((job, chunk, renderer.render_many(requests), None))
        except Exception as exc:  # the job's future raises it
            results.put((job, chunk, None, f"{type(exc).__name__}: {exc}"))


class CropRenderPool:
    """`workers` CropRenderers in spawned processes (module docstring).

    Args:
        workers: the number of processes (one renderer each).
        variant: the Mitsuba variant, chosen here once (choose_variant) and used by every worker.
        spp: samples per pixel.

    Raises:
        ValueError: for workers < 1 or spp < 1.
        RenderError: when the variant asked for is not available or does not work.
    """

    def __init__(self, workers: int = 2, variant: str | None = None, spp: int = DEFAULT_SPP):
        from synthgen.render.mitsuba_variants import choose_variant

        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1 process, got {workers}")
        if int(spp) < 1:
            raise ValueError(f"spp must be >= 1 sample per pixel, got {spp}")
        self.variant = choose_variant(variant)
        ctx = mp.get_context("spawn")
        self._tasks = ctx.Queue()
        self._results = ctx.Queue()
        self._processes = [
            ctx.Process(
                target=_worker_main,
                args=(self.variant, int(spp), self._tasks, self._results, os.getpid()),
                daemon=True,
                name=f"crop-render-{i}",
            )
            for i in range(int(workers))
        ]
        for p in self._processes:
            p.start()
        self._lock = threading.Lock()
        self._jobs: dict[int, tuple[Future, list]] = {}  # job -> (future, per-chunk results)
        self._next_job = 0
        self._closed = False
        self._collector = threading.Thread(target=self._collect, name="crop-render-results", daemon=True)
        self._collector.start()

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids."""
        return [p.pid for p in self._processes if p.pid is not None]

    def submit(self, requests: Sequence[CropRequest]) -> Future:
        """Render `requests` in the workers; a Future of the crops (list[CropRender], in order).

        Raises:
            RuntimeError: when the pool is closed.
        """
        requests = list(requests)
        future: Future = Future()
        if not requests:
            future.set_result([])
            return future
        n = min(len(self._processes), len(requests))
        bounds = np.linspace(0, len(requests), n + 1).round().astype(int)
        with self._lock:
            if self._closed:
                raise RuntimeError("CropRenderPool: submit after close() (make a new pool)")
            job = self._next_job
            self._next_job += 1
            self._jobs[job] = (future, [None] * n)
        for chunk in range(n):
            self._tasks.put((job, chunk, requests[bounds[chunk] : bounds[chunk + 1]]))
        return future

    def render_many(self, requests: Sequence[CropRequest]) -> list[CropRender]:
        """`submit(requests).result()`: the crops, in order."""
        return self.submit(requests).result()

    def _collect(self) -> None:
        """Results -> futures; fails every pending future when a worker dies or cannot start."""
        while True:
            try:
                job, chunk, crops, error = self._results.get(timeout=PARENT_CHECK_S)
            except queue.Empty:
                if self._closed:
                    return
                if any(not p.is_alive() for p in self._processes):
                    self._fail_all("a crop-render worker exited unexpectedly")
                continue
            except (EOFError, OSError, ValueError):  # the queue was closed under us
                return
            if job == "start-failed":
                self._fail_all(f"a crop-render worker could not start: {error}")
                continue
            with self._lock:
                entry = self._jobs.get(job)
                if entry is None:
                    continue
                future, parts = entry
                if error is not None:
                    del self._jobs[job]
                else:
                    parts[chunk] = crops
                    if all(p is not None for p in parts):
                        del self._jobs[job]
                    else:
                        continue
            if error is not None:
                future.set_exception(RenderError(f"crop render in a worker failed: {error}"))
            else:
                future.set_result([c for part in parts for c in part])

    def _fail_all(self, why: str) -> None:
        with self._lock:
            pending, self._jobs = list(self._jobs.values()), {}
        for future, _ in pending:
            if not future.done():
                future.set_exception(RenderError(f"CropRenderPool: {why}"))

    def close(self, timeout_s: float = _CLOSE_TIMEOUT_S) -> None:
        """Stop the workers (each finishes its current chunk) and wait for them; kill stragglers."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for _ in self._processes:
            self._tasks.put(None)
        deadline = time.monotonic() + timeout_s
        for p in self._processes:
            p.join(max(0.0, deadline - time.monotonic()))
        for p in self._processes:
            if p.is_alive():
                p.terminate()
                p.join(_CLOSE_TIMEOUT_S)
            if p.is_alive():
                p.kill()
                p.join()
        self._collector.join(2 * PARENT_CHECK_S + 1)
        self._fail_all("closed before the job finished")
        for q in (self._tasks, self._results):
            q.close()
            q.join_thread()

    def __enter__(self) -> CropRenderPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
