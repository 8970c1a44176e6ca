"""SceneSpec and RenderResult: the plain data between sampler, renderers and annotation.

The sampler draws a SceneSpec (everything random already decided); a backend renders
it and returns a RenderResult; nothing downstream draws random numbers except from the
parameters recorded here (docs/architecture.md, "Flow"). All frames are the
OpenCV camera frame (x right, y down, z forward), lengths in metres. A backend never
reads YAML; it sees only a SceneSpec.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "AugmentSpec",
    "BackgroundSpec",
    "CameraSpec",
    "ExposureSpec",
    "LightSpec",
    "MaterialSpec",
    "ObjectSpec",
    "RenderResult",
    "RenderSettings",
    "SceneSpec",
]


@dataclass(frozen=True)
class CameraSpec:
    """Pinhole camera at the origin of the OpenCV frame. K row-major, pixels."""

    width: int
    height: int
    K: tuple[float, ...]  # 9 floats

    @property
    def K_array(self) -> np.ndarray:
        """(3, 3) float64."""
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)


@dataclass(frozen=True)
class MaterialSpec:
    """Per-instance material jitter.

    Attributes:
        hue_shift: added to the texture's hue, in turns (1.0 = full circle).
        saturation_scale, value_scale: multiply the texture's HSV saturation and value
            (each clipped to [0, 1]). All three act on the sRGB-encoded texture / vertex
            colours, before decoding: synthgen.core.colour.adjust_hsv (Blender: its
            Hue/Saturation/Value node, see synthgen.render.blender).
        roughness, specular: Principled BSDF parameters in [0, 1].
    """

    hue_shift: float = 0.0
    saturation_scale: float = 1.0
    value_scale: float = 1.0
    roughness: float = 0.5
    specular: float = 0.5


@dataclass(frozen=True)
class ObjectSpec:
    """One object instance: x_cam = R x_model + t.

    Attributes:
        instance_id: 1..n in the order of SceneSpec.objects; 0 is the background in
            RenderResult.instance_ids.
        mesh_folder: folder holding mesh.ply (metres) and, when textured, texture.png.
        R: 9 floats, row-major. t: 3 floats, metres.
    """

    instance_id: int
    class_name: str
    class_id: int
    mesh_folder: str
    R: tuple[float, ...]
    t: tuple[float, ...]
    material: MaterialSpec = field(default_factory=MaterialSpec)

    @property
    def R_array(self) -> np.ndarray:
        """(3, 3) float64."""
        return np.asarray(self.R, dtype=np.float64).reshape(3, 3)

    @property
    def t_array(self) -> np.ndarray:
        """(3,) float64, metres."""
        return np.asarray(self.t, dtype=np.float64)


@dataclass(frozen=True)
class LightSpec:
    """A spherical light in the camera frame.

    Attributes:
        position: (x, y, z) metres, camera frame.
        power_w: radiant power, watts (Blender's point-light "power").
        color: linear RGB, max component 1 (from the colour temperature).
        radius_m: sphere radius (soft shadows).
    """

    position: tuple[float, float, float]
    power_w: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    radius_m: float = 0.05
    color_temperature_k: float = 6500.0


@dataclass(frozen=True)
class BackgroundSpec:
    """Which background goes behind the objects (composited after rendering).

    Attributes:
        kind: "photo" (a file) or "procedural" (drawn from `seed`), or "none" (black).
        path: the photo, for kind "photo".
        seed: drawing seed (procedural texture, photo crop offset).
    """

    kind: str = "none"
    path: str | None = None
    seed: int = 0


@dataclass(frozen=True)
class AugmentSpec:
    """2D augmentation drawn by the sampler, applied after rendering, pose-exact.

    Attributes:
        shift_px: (dx, dy) integer translation of the image; cx, cy move by the same.
        rotate_deg: in-plane rotation about the principal point (R, t updated exactly).
        contrast: factor about the image's mean luma.
        saturation: luma-blend factor, y + s (x - y) towards each pixel's luma (as
            torchvision's adjust_saturation); not the HSV saturation scale of MaterialSpec.
        hue: shift in turns (synthgen.core.colour.adjust_hsv). exposure_stops: 2**stops gain.
        noise_std: Gaussian noise std (fraction of full scale), drawn from noise_seed.
        blur_sigma_px: Gaussian blur sigma (0 = none).
        flip: horizontal flip; never True in sampled specs (scene files refuse it), honoured
            by synthgen.finish.composite.warp_render for mirror-symmetric objects.
    """

    shift_px: tuple[int, int] = (0, 0)
    rotate_deg: float = 0.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    exposure_stops: float = 0.0
    noise_std: float = 0.0
    noise_seed: int = 0
    blur_sigma_px: float = 0.0
    flip: bool = False


@dataclass(frozen=True)
class ExposureSpec:
    """The exposure of the rendered objects, drawn per image (synthgen.finish.exposure).

    Attributes:
        mode: "auto" (meter the rendered objects, scale them to `target_brightness`) or
            "off" (the render's linear light as it is: the form of specs written before
            the exposure model, hence the default of a spec built in code).
        target_brightness: sRGB code value (0-255) the objects' metered median max-channel
            value is scaled to, before the offset.
        offset_stops: this image's offset from the target, in stops (gain 2**offset).
        highlight_percentile: per instance, the percentile of max-channel values kept at
            or below `highlight_level` (highlight protection); None: no protection.
        highlight_level: sRGB code value (0-255) of that limit.
        highlight_max_stops: the most the highlight protection may lower the gain, in
            stops (a specular glint does not black out the rest of the image).
        shoulder_knee: linear value above which the object's highlights are compressed
            smoothly towards 1 (a film-like shoulder); None: hard clip only.
    """

    mode: str = "off"
    target_brightness: float = 128.0
    offset_stops: float = 0.0
    highlight_percentile: float | None = 98.0
    highlight_level: float = 240.0
    highlight_max_stops: float = 1.0
    shoulder_knee: float | None = None


@dataclass(frozen=True)
class RenderSettings:
    """Quality settings: samples per pixel, denoiser on or off, preset name."""

    preset: str = "fast"
    samples: int = 8
    denoise: bool = False


@dataclass(frozen=True)
class SceneSpec:
    """Everything needed to render and annotate one image, all randomness decided.

    Attributes:
        ambient: uniform environment radiance (linear, RGB equal), 0 = dark.
        seed_path: (dataset seed, shard index, sample index) this spec was drawn from.
        exposure: how the finish stage exposes the rendered objects (ExposureSpec; "off"
            unless the sampler drew it, as in specs recorded before the exposure model).
    """

    camera: CameraSpec
    objects: tuple[ObjectSpec, ...]
    lights: tuple[LightSpec, ...] = ()
    ambient: float = 0.1
    background: BackgroundSpec = field(default_factory=BackgroundSpec)
    augmentation: AugmentSpec = field(default_factory=AugmentSpec)
    render: RenderSettings = field(default_factory=RenderSettings)
    seed_path: tuple[int, int, int] = (0, 0, 0)
    exposure: ExposureSpec = field(default_factory=ExposureSpec)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (tuples become lists)."""
        return asdict(self)


@dataclass
class RenderResult:
    """What a backend returns for one SceneSpec: every array is the spec camera's
    (height, width), pixel (u, v) seen through that camera's K. The finish stage renders
    a window camera (synthgen.finish.composite.render_camera), so the arrays of its render
    may be larger than the final image; warp_render maps them to it.

    Attributes:
        rgb: (H, W, 3) float32 linear light, premultiplied by alpha (black background).
        alpha: (H, W) float32 coverage in [0, 1] (anti-aliased object edges).
        instance_ids: (H, W) uint16, 0 background, k for SceneSpec.objects[k - 1];
            exact (never filtered or denoised): the object seen at the pixel centre.
        depth: (H, W) float32 z in metres along the optical axis (not ray length), 0
            where no object is seen.
        renderer: backend name ("blender", "mitsuba").
        info: backend details (version, variant, samples, render_seconds, ...).
    """

    rgb: np.ndarray
    alpha: np.ndarray
    instance_ids: np.ndarray
    depth: np.ndarray
    renderer: str
    info: dict[str, Any] = field(default_factory=dict)
