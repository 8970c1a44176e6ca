"""Scene YAML -> frozen dataclasses, validated once at the boundary.

Every error a user can cause names the file, the field path, the bad value and the
expected form, e.g. ``scenes/dice.yaml: pose.z: [0.9, 0.3] (expected [min, max] with
0 < min <= max, metres)``. Unknown keys are errors. Defaults live here and nowhere else.
"""

from __future__ import annotations

import hashlib
import json
import math
import reprlib
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from synthgen.core.geometry import NOT_ZERO_SKEW, pinhole_problem

__all__ = [
    "CAMERA_PRESETS",
    "RENDER_PRESETS",
    "AugmentationConfig",
    "BackgroundConfig",
    "CameraConfig",
    "ConfigError",
    "ExposureConfig",
    "LightingConfig",
    "MaterialsConfig",
    "ObjectsConfig",
    "OutputConfig",
    "PoseConfig",
    "RenderConfig",
    "SceneConfig",
    "config_from_record",
    "config_hash",
    "load_scene_config",
    "parse_scene_config",
    "recorded_config",
    "software_versions",
]


class ConfigError(ValueError):
    """A scene file that cannot be used; the message says where and how to fix it."""


# Nominal intrinsics. Kinect v2 colour: the iai_kinect2 factory defaults (calibrate your
# own sensor for real use); the crop keeps the 640x480 centre of the 1920x1080 image.
# PrimeSense: the LINEMOD / BOP lm camera.
# samples per pixel and denoiser per preset; a scene's render.samples overrides samples.
RENDER_PRESETS: dict[str, dict[str, object]] = {
    "fast": {"samples": 8, "denoise": False},
    "quality": {"samples": 64, "denoise": True},
}

CAMERA_PRESETS: dict[str, tuple[int, int, tuple[float, float, float, float]]] = {
    "kinect_v2_color": (1920, 1080, (1081.3720703125, 1081.3720703125, 959.5, 539.5)),
    "kinect_v2_color_crop": (640, 480, (1081.3720703125, 1081.3720703125, 319.5, 239.5)),
    "kinect_v2_color_half": (960, 540, (540.68603515625, 540.68603515625, 479.5, 269.5)),
    "primesense_lm": (640, 480, (572.4114, 573.57043, 325.2611, 242.04899)),
}


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera. K is 3x3 (pixels); jitter: relative focal, absolute principal (px)."""

    width: int
    height: int
    K: tuple[tuple[float, float, float], ...]
    preset: str | None = None
    focal_jitter: float = 0.0
    principal_jitter_px: float = 0.0

    @property
    def K_array(self) -> np.ndarray:
        """K as a (3, 3) float64 array."""
        return np.array(self.K, dtype=np.float64)


@dataclass(frozen=True)
class ObjectsConfig:
    """Which classes appear and how many instances per image (count inclusive)."""

    classes: tuple[str, ...]
    count: tuple[int, int] = (1, 1)
    asset_dirs: tuple[str, ...] = ()


@dataclass(frozen=True)
class PoseConfig:
    """Eq. 3.12 sampling. z/x/y in metres; z None means derived from geometry ("auto").

    z_far (with z auto): "per_class" gives each class the depth at which its own diameter
    still spans min_diameter_px, so every class has the same apparent-size range;
    "shared" gives all classes Eq. 3.12's single d_zmax, the nearest of those depths, so a
    small class looks smaller than a large one, as in a real scene.
    """

    mode: str = "frustum"
    z: tuple[float, float] | None = None
    z_far: str = "per_class"
    x: tuple[float, float] | None = None
    y: tuple[float, float] | None = None
    min_in_view: float = 0.8
    min_diameter_px: float = 32.0
    rotation: str = "uniform"
    max_attempts: int = 200
    collision: str = "mesh"


@dataclass(frozen=True)
class LightingConfig:
    """Lights on a hemisphere around the objects' centroid (degrees, metres, watts, kelvin)."""

    count: tuple[int, int] = (1, 3)
    intensity_w: tuple[float, float] = (20.0, 120.0)
    color_temperature_k: tuple[float, float] = (3000.0, 7500.0)
    elevation_deg: tuple[float, float] = (15.0, 85.0)
    distance_m: tuple[float, float] = (0.5, 2.0)
    ambient: tuple[float, float] = (0.05, 0.4)


@dataclass(frozen=True)
class MaterialsConfig:
    """Texture jitter and BSDF ranges.

    Each instance draws hue_shift in [-hue_jitter, hue_jitter] (turns),
    saturation_scale in 1 +- saturation_jitter and value_scale in 1 +- value_jitter: the
    parameters of synthgen.core.colour.adjust_hsv (HSV saturation and value scales).
    """

    hue_jitter: float = 0.02
    saturation_jitter: float = 0.15
    value_jitter: float = 0.15
    roughness: tuple[float, float] = (0.3, 0.9)
    specular: tuple[float, float] = (0.1, 0.5)


@dataclass(frozen=True)
class BackgroundConfig:
    """Where backgrounds come from: 'builtin' or a folder (VOC layout or plain images)."""

    source: str = "builtin"
    image_set: str | None = None
    procedural_fraction: float = 0.25


@dataclass(frozen=True)
class AugmentationConfig:
    """Pose-consistent 2D augmentation ranges (pixels, degrees, factors, stops).

    `saturation` is the range of the luma-blend factor (y + s (x - y) towards the pixel's
    luma, synthgen.finish.composite.augment_colour), not an HSV saturation scale; `hue`
    bounds the hue shift in turns (synthgen.core.colour.adjust_hsv). `flip` is always
    False: `flip: true` is refused when the file is read (see `_augmentation`); the field
    stays so that recorded configs (manifests) and their config_hash keep their form.
    """

    shift_px: float = 0.0
    rotate_deg: float = 0.0
    contrast: tuple[float, float] = (1.0, 1.0)
    saturation: tuple[float, float] = (1.0, 1.0)
    hue: float = 0.0
    exposure_stops: tuple[float, float] = (0.0, 0.0)
    noise_std: float = 0.0
    blur_sigma_px: tuple[float, float] = (0.0, 0.0)
    flip: bool = False


@dataclass(frozen=True)
class ExposureConfig:
    """Auto-exposure of the rendered objects (synthgen.finish.exposure, docs/exposure.md).

    mode "auto" meters each image's rendered objects (each instance's median max-channel
    value, linear; their median) and scales them so that it lands on `target_brightness`
    (an sRGB code value, 0-255) times 2**offset, the offset drawn per image, uniform in
    `offset_stops`, unless that would put some instance's `highlight_percentile`-th
    percentile above `highlight_level` (sRGB code value): then the gain is lowered to
    keep it there, by at most `highlight_max_stops` (None percentile: no highlight
    protection). `shoulder_knee` (linear, in (0, 1),
    or None) compresses highlights above it instead of clipping. mode "off" keeps the
    render's own scale (the light powers decide).
    """

    mode: str = "auto"
    target_brightness: float = 128.0
    offset_stops: tuple[float, float] = (-0.5, 0.5)
    highlight_percentile: float | None = 98.0
    highlight_level: float = 240.0
    highlight_max_stops: float = 1.0
    shoulder_knee: float | None = None


@dataclass(frozen=True)
class OutputConfig:
    """What a render run writes. splits: name -> fraction, fractions summing to 1."""

    images: int = 100
    shard_size: int = 100
    image_format: str = "jpg"
    jpeg_quality: int = 95
    depth: bool = True
    splits: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class RenderConfig:
    """Renderer and quality preset; samples None means the preset's own."""

    renderer: str = "blender"
    preset: str = "fast"
    samples: int | None = None


@dataclass(frozen=True)
class SceneConfig:
    """One validated scene file."""

    name: str
    source: str
    camera: CameraConfig
    objects: ObjectsConfig
    seed: int = 0
    pose: PoseConfig = field(default_factory=PoseConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    materials: MaterialsConfig = field(default_factory=MaterialsConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    exposure: ExposureConfig = field(default_factory=ExposureConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


# Bad values are quoted in messages, but never at any length: a YAML file can nest deeply
# or share one list through aliases a billion times.
_QUOTE = reprlib.Repr()
_QUOTE.maxstring, _QUOTE.maxother, _QUOTE.maxlevel = 120, 120, 4
_QUOTE.maxlist = _QUOTE.maxtuple = _QUOTE.maxdict = _QUOTE.maxset = 12


def _is_number(value: Any) -> bool:
    """A finite int or float; bools (YAML yes/no/true) are not numbers here."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return isinstance(value, int) or math.isfinite(value)


class _Section:
    """Reads one mapping of the YAML, tracking which keys were used."""

    def __init__(self, source: str, path: str, data: Any):
        self.source, self.path = source, path
        if data is None:
            data = {}
        if not isinstance(data, dict):
            self.fail(data, "a mapping of fields, key: value", where=path or "top level")
        self.data = data
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, value: Any, expected: str, where: str | None = None, problem: str = "") -> None:
        what = _QUOTE.repr(value) + (f": {problem}" if problem else "")
        raise ConfigError(f"{self.source}: {where}: {what} (expected {expected})")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def section(self, key: str) -> _Section:
        return _Section(self.source, self.where(key), self.raw(key))

    def number(self, key: str, default: float, lo: float | None = None, hi: float | None = None,
               integer: bool = False) -> Any:  # fmt: skip
        """A finite number in [lo, hi]."""
        value = self.raw(key, default)
        kind = "an integer" if integer else "a number"
        rng = _range_text(lo, hi)
        ok_type = isinstance(value, int) if integer else _is_number(value)
        if isinstance(value, bool) or not ok_type:
            self.fail(value, kind + rng, self.where(key))
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            self.fail(value, kind + rng, self.where(key))
        return int(value) if integer else float(value)

    def interval(self, key: str, default: tuple | None, lo: float | None = None, hi: float | None = None,
                 integer: bool = False, unit: str = "") -> Any:  # fmt: skip
        value = self.raw(key, default)
        if value is None:
            return None
        kind = "integers" if integer else "numbers"
        expected = f"[min, max], {kind}{_range_text(lo, hi)} with min <= max" + (f", {unit}" if unit else "")
        if isinstance(value, int | float) and not isinstance(value, bool):
            value = [value, value]
        if not isinstance(value, list | tuple) or len(value) != 2:
            self.fail(value, expected, self.where(key))
        for v in value:
            bad_type = not isinstance(v, int) if integer else not _is_number(v)
            if isinstance(v, bool) or bad_type:
                self.fail(value, expected, self.where(key))
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                self.fail(value, expected, self.where(key))
        if value[0] > value[1]:
            self.fail(list(value), expected, self.where(key), problem=f"min {value[0]} > max {value[1]}")
        cast = int if integer else float
        return (cast(value[0]), cast(value[1]))

    def choice(self, key: str, default: str, options: tuple[str, ...]) -> str:
        value = self.raw(key, default)
        if value not in options:
            self.fail(value, "one of " + ", ".join(options), self.where(key))
        return value

    def string(self, key: str, default: str | None) -> str | None:
        value = self.raw(key, default)
        if value is not None and not isinstance(value, str):
            self.fail(value, "a string", self.where(key))
        return value

    def boolean(self, key: str, default: bool) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            self.fail(value, "true or false", self.where(key))
        return value

    def finish(self, allowed_hint: str = "") -> None:
        unknown = [k for k in self.data if k not in self.used]
        if unknown:
            known = ", ".join(sorted(self.used))
            raise ConfigError(
                f"{self.source}: {self.where(str(unknown[0]))}: unknown key (expected one of: {known}){allowed_hint}"
            )


def _range_text(lo: float | None, hi: float | None) -> str:
    if lo is not None and hi is not None:
        return f" in [{lo}, {hi}]"
    if lo is not None:
        return f" >= {lo}"
    if hi is not None:
        return f" <= {hi}"
    return ""


def _camera(sec: _Section) -> CameraConfig:
    preset = sec.string("preset", None)
    if preset is not None and preset not in CAMERA_PRESETS:
        sec.fail(preset, "one of " + ", ".join(CAMERA_PRESETS), sec.where("preset"))
    missing = [k for k in ("width", "height", "K") if sec.data.get(k) is None]  # `K:` alone is null
    if preset is None and missing:
        raise ConfigError(
            f"{sec.source}: {sec.path}: missing {', '.join(missing)} "
            f"(expected width, height and K, or a preset: {', '.join(CAMERA_PRESETS)})"
        )
    width0, height0, (fx, fy, cx, cy) = CAMERA_PRESETS[preset] if preset else (0, 0, (0, 0, 0, 0))
    width = sec.number("width", width0, lo=16, hi=8192, integer=True)
    height = sec.number("height", height0, lo=16, hi=8192, integer=True)
    K = sec.raw("K", None)
    expected_K = "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] or [fx, fy, cx, cy] with fx, fy > 0 (pixels)"  # PINHOLE_FORM
    if K is not None:
        is_num = _is_number
        flat = None
        if isinstance(K, list) and len(K) == 4 and all(is_num(v) for v in K):
            flat = np.array(K, dtype=np.float64)
        elif (
            isinstance(K, list)
            and len(K) == 3
            and all(isinstance(r, list) and len(r) == 3 and all(is_num(v) for v in r) for r in K)
        ):
            flat = np.array(K, dtype=np.float64).reshape(-1)
        if flat is None:
            sec.fail(K, expected_K, sec.where("K"))
        m = (
            flat.reshape(3, 3)
            if flat.size == 9
            else np.array([[flat[0], 0, flat[2]], [0, flat[1], flat[3]], [0, 0, 1]])
        )
        problem = pinhole_problem(m)
        if problem == NOT_ZERO_SKEW:
            sec.fail(K, expected_K, sec.where("K"), problem=problem)
        if problem is not None:
            sec.fail(K, expected_K, sec.where("K"))
        fx, fy, cx, cy = m[0, 0], m[1, 1], m[0, 2], m[1, 2]
    elif width != width0 or height != height0:
        # A preset resized: keep the field of view, scale K with the image.
        sx, sy = width / width0, height / height0
        fx, fy, cx, cy = fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        sec.fail([cx, cy], f"a principal point inside the {width}x{height} image", sec.where("K"))
    jitter = sec.section("intrinsics_jitter")
    focal = jitter.number("focal", 0.0, lo=0.0, hi=0.5)
    principal = jitter.number("principal_px", 0.0, lo=0.0, hi=min(width, height) / 4)
    jitter.finish()
    sec.finish()
    K3 = ((float(fx), 0.0, float(cx)), (0.0, float(fy), float(cy)), (0.0, 0.0, 1.0))
    return CameraConfig(width, height, K3, preset, focal, principal)


def _objects(sec: _Section, known_classes: list[str] | None) -> ObjectsConfig:
    classes = sec.raw("classes", None)
    if not isinstance(classes, list) or not classes or not all(isinstance(c, str) for c in classes):
        sec.fail(classes, "a non-empty list of class names, e.g. [die]", sec.where("classes"))
    if len(set(classes)) != len(classes):
        sec.fail(classes, "each class listed once", sec.where("classes"))
    count = sec.interval("count", (1, 1), lo=1, hi=50, integer=True)
    dirs = sec.raw("asset_dirs", [])
    if not isinstance(dirs, list) or not all(isinstance(d, str) for d in dirs):
        sec.fail(dirs, "a list of folder paths holding imported assets' metadata", sec.where("asset_dirs"))
    sec.finish()
    base = Path(sec.source).parent
    try:
        dirs = [str((base / d).resolve()) if not Path(d).is_absolute() else d for d in dirs]
        missing = [d for d in dirs if not Path(d).is_dir()]
    except (OSError, ValueError):  # a path the OS refuses (a NUL byte, too long)
        missing = dirs
    if missing:
        sec.fail(missing[0], "existing folders of asset metadata (synthgen assets import --into FOLDER), "
                 "relative to the scene file", sec.where("asset_dirs"), problem="no such folder")  # fmt: skip
    if known_classes is not None:
        from synthgen.assets.registry import load_registry

        try:
            registry = load_registry(dirs)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            sec.fail(dirs, "folders of valid asset metadata YAML", sec.where("asset_dirs"), problem=str(exc))
        known = known_classes + [n for n in registry.names() if n not in known_classes] if dirs else known_classes
        for c in classes:
            if c not in known:
                sec.fail(c, "a known class: " + ", ".join(known) + " (or import it: synthgen assets import)",
                         sec.where("classes"))  # fmt: skip
        try:  # class ids need be unique only among this scene's classes
            registry.check_unique_ids([c for c in classes if c in registry], sec.source)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return ObjectsConfig(tuple(classes), count, tuple(dirs))


def _pose(sec: _Section) -> PoseConfig:
    mode = sec.choice("mode", "frustum", ("frustum", "box"))
    z_raw = sec.raw("z", "auto")
    z = None
    if z_raw != "auto":
        if any(_is_number(v) and v <= 0 for v in (z_raw if isinstance(z_raw, list | tuple) else [z_raw])):
            sec.fail(z_raw, "[min, max] in [0.001, 100.0] metres with min <= max, or auto",
                     sec.where("z"), problem="depths must be > 0 (in front of the camera)")  # fmt: skip
        sec.used.discard("z")
        z = sec.interval("z", None, lo=1e-3, hi=100.0, unit="metres, or auto")
    x = sec.interval("x", None, lo=-100.0, hi=100.0, unit="metres")
    y = sec.interval("y", None, lo=-100.0, hi=100.0, unit="metres")
    if mode == "box":
        for key, val in (("z", z), ("x", x), ("y", y)):
            if val is None:
                raise ConfigError(
                    f"{sec.source}: {sec.where(key)}: missing (box mode takes literal bounds: "
                    f"give {key}: [min, max] in metres, or use mode: frustum)"
                )
    elif x is not None or y is not None:
        key = "x" if x is not None else "y"
        sec.fail(list(x or y), "no x/y in frustum mode (lateral bounds follow the camera; use mode: box)",
                 sec.where(key))  # fmt: skip
    min_in_view = sec.number("min_in_view", 0.8, lo=0.0, hi=1.0)
    if min_in_view == 0:
        sec.fail(0, "a number in (0.0, 1.0], the least fraction of each object's silhouette inside the image",
                 sec.where("min_in_view"), problem="would accept objects wholly out of view")  # fmt: skip
    cfg = PoseConfig(
        mode=mode,
        z=z,
        x=x,
        y=y,
        min_in_view=min_in_view,
        min_diameter_px=sec.number("min_diameter_px", 32.0, lo=1.0),
        rotation=sec.choice("rotation", "uniform", ("uniform", "identity")),
        max_attempts=sec.number("max_attempts", 200, lo=1, hi=100000, integer=True),
        collision=sec.choice("collision", "mesh", ("mesh", "sphere")),
        z_far=sec.choice("z_far", "per_class", ("per_class", "shared")),
    )
    if z is not None and sec.has("z_far"):
        sec.fail(cfg.z_far, "no z_far when z is given (z_far chooses how z: auto ends; drop one of them)",
                 sec.where("z_far"))  # fmt: skip
    sec.finish()
    return cfg


def _lighting(sec: _Section) -> LightingConfig:
    cfg = LightingConfig(
        count=sec.interval("count", (1, 3), lo=0, hi=16, integer=True),
        intensity_w=sec.interval("intensity_w", (20.0, 120.0), lo=0.0, unit="watts"),
        color_temperature_k=sec.interval("color_temperature_k", (3000.0, 7500.0), lo=1000.0, hi=40000.0, unit="kelvin"),
        elevation_deg=sec.interval("elevation_deg", (15.0, 85.0), lo=-90.0, hi=90.0, unit="degrees"),
        distance_m=sec.interval("distance_m", (0.5, 2.0), lo=0.01, unit="metres"),
        ambient=sec.interval("ambient", (0.05, 0.4), lo=0.0, hi=10.0),
    )
    sec.finish()
    return cfg


def _materials(sec: _Section) -> MaterialsConfig:
    cfg = MaterialsConfig(
        hue_jitter=sec.number("hue_jitter", 0.02, lo=0.0, hi=0.5),
        saturation_jitter=sec.number("saturation_jitter", 0.15, lo=0.0, hi=1.0),
        value_jitter=sec.number("value_jitter", 0.15, lo=0.0, hi=1.0),
        roughness=sec.interval("roughness", (0.3, 0.9), lo=0.0, hi=1.0),
        specular=sec.interval("specular", (0.1, 0.5), lo=0.0, hi=1.0),
    )
    sec.finish()
    return cfg


def _background(sec: _Section) -> BackgroundConfig:
    source = sec.string("source", "builtin")
    if source != "builtin":
        path = Path(source) if Path(source).is_absolute() else (Path(sec.source).parent / source)
        try:
            is_dir = path.is_dir()
        except (OSError, ValueError):  # a path the OS refuses (a NUL byte, too long)
            is_dir = False
        if not is_dir:
            sec.fail(source, "'builtin' or an existing folder of images (VOC layout or plain)", sec.where("source"))
        source = str(path.resolve())
    cfg = BackgroundConfig(
        source=source,
        image_set=sec.string("image_set", None),
        procedural_fraction=sec.number("procedural_fraction", 0.25, lo=0.0, hi=1.0),
    )
    sec.finish()
    return cfg


def _augmentation(sec: _Section) -> AugmentationConfig:
    """The augmentation section. `flip: true` is refused: a mirrored image is pose-exact
    only for mirror-symmetric classes with a known mirror plane, and no class declares
    one (every assets_meta/*.yaml has mirror_symmetric: false and no plane)."""
    if sec.boolean("flip", False):
        raise ConfigError(
            f"{sec.source}: {sec.where('flip')}: true is not supported (expected false or no flip key: no object "
            "class declares a mirror plane, so a flipped image would not match its poses; use rotate_deg and "
            "shift_px for geometric augmentation)"
        )
    cfg = AugmentationConfig(
        shift_px=sec.number("shift_px", 0.0, lo=0.0, hi=1000.0),
        rotate_deg=sec.number("rotate_deg", 0.0, lo=0.0, hi=180.0),
        contrast=sec.interval("contrast", (1.0, 1.0), lo=0.0, hi=4.0),
        saturation=sec.interval("saturation", (1.0, 1.0), lo=0.0, hi=4.0),
        hue=sec.number("hue", 0.0, lo=0.0, hi=0.5),
        exposure_stops=sec.interval("exposure_stops", (0.0, 0.0), lo=-8.0, hi=8.0),
        noise_std=sec.number("noise_std", 0.0, lo=0.0, hi=0.5),
        blur_sigma_px=sec.interval("blur_sigma_px", (0.0, 0.0), lo=0.0, hi=20.0),
    )
    sec.finish()
    return cfg


def _exposure(sec: _Section) -> ExposureConfig:
    """The exposure section; every key optional (ExposureConfig's defaults)."""
    default = ExposureConfig()
    mode = sec.choice("mode", default.mode, ("auto", "off"))
    knee = sec.raw("shoulder_knee", default.shoulder_knee)
    if knee is not None:
        if isinstance(knee, bool) or not isinstance(knee, int | float) or not 0.05 <= knee <= 0.95:
            sec.fail(knee, "a linear value in [0.05, 0.95], or null for a hard clip", sec.where("shoulder_knee"))
        knee = float(knee)
    percentile = sec.raw("highlight_percentile", default.highlight_percentile)
    if percentile is not None:
        if isinstance(percentile, bool) or not isinstance(percentile, int | float) or not 50 <= percentile <= 100:
            sec.fail(percentile, "a percentile in [50, 100], or null for no highlight protection",
                     sec.where("highlight_percentile"))  # fmt: skip
        percentile = float(percentile)
    target = sec.number("target_brightness", default.target_brightness, lo=1.0, hi=254.0)
    level = sec.number("highlight_level", default.highlight_level, lo=1.0, hi=255.0)
    if level < target:
        sec.fail(level, f"highlight_level >= target_brightness ({target:g}), sRGB code values 0-255",
                 sec.where("highlight_level"))  # fmt: skip
    cfg = ExposureConfig(
        mode=mode,
        target_brightness=target,
        offset_stops=sec.interval("offset_stops", default.offset_stops, lo=-4.0, hi=4.0, unit="stops"),
        highlight_percentile=percentile,
        highlight_level=level,
        highlight_max_stops=sec.number("highlight_max_stops", default.highlight_max_stops, lo=0.0, hi=10.0),
        shoulder_knee=knee,
    )
    sec.finish(" (see docs/exposure.md)")
    return cfg


def _output(sec: _Section) -> OutputConfig:
    splits_raw = sec.raw("splits", None)
    splits: tuple[tuple[str, float], ...] = ()
    expected = "a mapping split name -> fraction, fractions > 0 summing to 1, e.g. {train: 0.9, val: 0.1}"
    if splits_raw is not None:
        if not isinstance(splits_raw, dict) or not splits_raw:
            sec.fail(splits_raw, expected, sec.where("splits"))
        for name, frac in splits_raw.items():
            if not isinstance(name, str) or not name.isidentifier():
                sec.fail(name, "split names that are plain words (train, val, test)", sec.where("splits"))
            if not _is_number(frac) or frac <= 0:
                sec.fail(splits_raw, expected, sec.where("splits"))
        if abs(sum(splits_raw.values()) - 1.0) > 1e-6:
            sec.fail(splits_raw, expected, sec.where("splits"), problem=f"fractions sum to {sum(splits_raw.values())}")
        splits = tuple((str(k), float(v)) for k, v in splits_raw.items())
    cfg = OutputConfig(
        images=sec.number("images", 100, lo=1, integer=True),
        shard_size=sec.number("shard_size", 100, lo=1, integer=True),
        image_format=sec.choice("image_format", "jpg", ("jpg", "png")),
        jpeg_quality=sec.number("jpeg_quality", 95, lo=1, hi=100, integer=True),
        depth=sec.boolean("depth", True),
        splits=splits,
    )
    sec.finish()
    return cfg


def _render(sec: _Section) -> RenderConfig:
    samples = sec.raw("samples", None)
    if samples is not None:
        sec.used.discard("samples")
        samples = sec.number("samples", 0, lo=1, hi=65536, integer=True)
    cfg = RenderConfig(
        renderer=sec.choice("renderer", "blender", ("blender", "mitsuba")),
        preset=sec.choice("preset", "fast", tuple(RENDER_PRESETS)),
        samples=samples,
    )
    sec.finish()
    return cfg


def parse_scene_config(data: Any, source: str = "<scene>", known_classes: list[str] | None = None) -> SceneConfig:
    """Validate a parsed YAML mapping into a SceneConfig.

    Args:
        data: the YAML document (a mapping).
        source: file name quoted in errors.
        known_classes: class names to check `objects.classes` against; None skips the
            check (the registry is then consulted by whoever samples).

    Raises:
        ConfigError: naming source, field, value and the expected form.
    """
    top = _Section(source, "", data)
    name = top.string("name", Path(source).stem)
    seed = top.number("seed", 0, lo=0, hi=2**63 - 1, integer=True)
    if not top.has("camera"):
        raise ConfigError(f"{source}: camera: missing (expected a camera section with a preset or width, height, K)")
    if not top.has("objects"):
        raise ConfigError(f"{source}: objects: missing (expected objects: {{classes: [die], count: [1, 5]}})")
    cfg = SceneConfig(
        name=name,
        source=source,
        seed=seed,
        camera=_camera(top.section("camera")),
        objects=_objects(top.section("objects"), known_classes),
        pose=_pose(top.section("pose")),
        lighting=_lighting(top.section("lighting")),
        materials=_materials(top.section("materials")),
        background=_background(top.section("background")),
        augmentation=_augmentation(top.section("augmentation")),
        exposure=_exposure(top.section("exposure")),
        output=_output(top.section("output")),
        render=_render(top.section("render")),
    )
    top.finish()
    return cfg


def load_scene_config(path: str | Path, check_classes: bool = True) -> SceneConfig:
    """Read and validate a scene YAML file.

    Args:
        path: the scene file.
        check_classes: verify `objects.classes` against the asset registry.

    Raises:
        ConfigError: for a missing file, invalid YAML or any invalid field.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such scene file (expected a YAML file such as scenes/dice.yaml)")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot be read as UTF-8 text ({exc}) (expected a YAML scene file)") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to read (expected a YAML scene file)") from None
    known = None
    if check_classes:
        from synthgen.assets.registry import load_registry

        known = load_registry().names()
    return parse_scene_config(data, str(path), known)


# ----------------------------------------------------------------------------- the recorded config
# What a manifest records (recorded_config), its hash (config_hash), its rebuild (config_from_record).

# Fields added after datasets were first recorded, each with the value that renders what
# the code did before it existed: at that value the field is left out of the record, so
# the manifests written before it still match their config_hash and rebuild the same.
_LATER_FIELDS = {("pose", "z_far"): "per_class"}


def recorded_config(config: SceneConfig) -> dict:
    """The resolved config as a manifest records it ("config"), and as config_hash hashes it."""
    data = asdict(config)
    for (section, name), legacy in _LATER_FIELDS.items():
        if data[section].get(name) == legacy:
            del data[section][name]
    return data


def config_hash(config: SceneConfig) -> str:
    """sha256 of the resolved config: what decides every pixel and annotation."""
    return hashlib.sha256(json.dumps(recorded_config(config), sort_keys=True).encode()).hexdigest()


def software_versions(renderer: str) -> dict[str, str]:
    """The versions a manifest records: synthgen, bpy, mitsuba, numpy and the renderer used."""
    from importlib.metadata import PackageNotFoundError, version

    import synthgen

    out = {"synthgen": synthgen.__version__}
    for package in ("bpy", "mitsuba", "numpy"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = "not installed"
    out["renderer"] = renderer
    return out


_RECORDED_SECTIONS: dict[str, type] = {
    "camera": CameraConfig,
    "objects": ObjectsConfig,
    "pose": PoseConfig,
    "lighting": LightingConfig,
    "materials": MaterialsConfig,
    "background": BackgroundConfig,
    "augmentation": AugmentationConfig,
    "exposure": ExposureConfig,
    "output": OutputConfig,
    "render": RenderConfig,
}
# What a recorded config without an exposure section was rendered with: the render as it was.
_LEGACY_EXPOSURE = ExposureConfig(mode="off", offset_stops=(0.0, 0.0), shoulder_knee=None)


def _tuples(value: Any) -> Any:
    """JSON lists back into the tuples the config dataclasses hold (recursively)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _build_recorded(cls: type, data: Any, where: str, sections: dict[str, type] | None = None) -> Any:
    """One dataclass from its recorded fields; `sections` names the fields that are dataclasses too."""
    if not isinstance(data, dict):
        raise ValueError(f"dataset.json: {where}: expected a mapping, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(
            f"dataset.json: {where}: unknown field(s) {unknown} (expected only {sorted(known)}; "
            "written by a newer synthgen?)"
        )
    missing = [
        name for name, f in known.items() if name not in data and f.default is MISSING and f.default_factory is MISSING
    ]
    if missing:
        raise ValueError(f"dataset.json: {where}: missing field(s) {missing}")
    kwargs = {}
    for name, value in data.items():
        if sections and name in sections:
            kwargs[name] = _build_recorded(sections[name], value, f"{where}.{name}")
        else:
            kwargs[name] = _tuples(value)
    return cls(**kwargs)


def config_from_record(data: dict[str, Any]) -> SceneConfig:
    """The SceneConfig whose `recorded_config` a dataset's manifest records as "config".

    The record holds the resolved, already validated config, so the dataclasses are
    rebuilt directly (lists become tuples again) rather than re-parsed from YAML;
    `config_hash` of the result equals the manifest's config_hash for a faithful
    rebuild. A record written before the exposure model has no "exposure" section: its
    images were not exposed, so it rebuilds with exposure mode "off".

    Args:
        data: the "config" of DIR/dataset.json, as parsed JSON.

    Raises:
        ValueError: naming the section and field (`dataset.json: config.pose: ...`) that
            is unknown, missing or not a mapping.
    """
    config = _build_recorded(SceneConfig, data, "config", _RECORDED_SECTIONS)
    if isinstance(data, dict) and "exposure" not in data:
        config = replace(config, exposure=_LEGACY_EXPOSURE)
    return config
