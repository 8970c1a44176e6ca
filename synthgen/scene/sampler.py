"""Scene config + assets + seed -> SceneSpec: every random choice of one image.

Each sample draws from generators derived from (dataset seed, shard, index) with numpy
SeedSequence spawn keys: (shard, index) for the object poses (the same stream as
`poses.ScenePoseSampler`), (shard, index, k) for camera jitter, lights, materials,
background, augmentation and exposure offset, so one part can change without shifting
the others (the exposure stream, k = 6, came last: every earlier draw of a seed stays).
The draw is separate from the apply (torchvision-v2 style): renderers and
augmenters only apply what is recorded here.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from synthgen.core.geometry import augmented_camera, rotate_poses
from synthgen.core.silhouette import silhouette
from synthgen.scene.config import RENDER_PRESETS, ConfigError, SceneConfig
from synthgen.scene.poses import PlacedObject, ScenePoseSampler, sample_rng, sample_scene_poses
from synthgen.scene.spec import (
    AugmentSpec,
    BackgroundSpec,
    CameraSpec,
    ExposureSpec,
    LightSpec,
    MaterialSpec,
    ObjectSpec,
    RenderSettings,
    SceneSpec,
)

__all__ = ["SceneSampler", "augmented_camera_and_poses", "color_temperature_to_rgb"]

_CAMERA, _LIGHTS, _MATERIALS, _BACKGROUND, _AUGMENT, _EXPOSURE = 1, 2, 3, 4, 5, 6
_AUGMENT_TRIES = 20


def _stream(seed: int, shard: int, index: int, part: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(shard, index, part)))


def color_temperature_to_rgb(kelvin: float) -> tuple[float, float, float]:
    """Linear RGB (max component 1) of a black body, after Tanner Helland's sRGB fit (1000-40000 K)."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    from synthgen.core.colour import srgb_to_linear

    linear = srgb_to_linear(np.clip(np.array([r, g, b]) / 255.0, 0, 1)).astype(np.float64)
    return tuple(float(c) for c in linear / linear.max())  # type: ignore[return-value]


def augmented_camera_and_poses(
    K: np.ndarray, objects: list[tuple[np.ndarray, np.ndarray]], aug: AugmentSpec
) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """K and poses after the geometric part of an augmentation (shift, in-plane rotation).

    The camera comes from synthgen.core.geometry.augmented_camera, the function the image
    warp (synthgen.finish.composite.warp_render) calls too: a rotation of the camera by
    Rz(a) about its optical axis maps every pose to (Rz R, Rz t), a shift by (dx, dy)
    pixels adds (dx, dy) to (cx, cy).

    Args:
        K: (3, 3) intrinsics of the render. objects: (R (3, 3), t (3,) metres) per object.
        aug: the drawn augmentation.

    Raises:
        ValueError: aug.flip (scene files refuse flips: no class declares a mirror plane).
    """
    if aug.flip:
        raise ValueError("augmented_camera_and_poses: flipped augmentations are not sampled (augmentation.flip)")
    _, K_new, Rz = augmented_camera(K, aug.rotate_deg, aug.shift_px)
    return K_new, [rotate_poses(Rz, R, t) for R, t in objects]


class SceneSampler:
    """Draws the SceneSpec of any (shard, index) of a scene; checks feasibility up front."""

    def __init__(self, config: SceneConfig, registry=None, backgrounds=None):
        """Build the pose sampler and backgrounds of a scene.

        Raises:
            ConfigError: config.augmentation.flip (a config built in code; scene files
                refuse it when read), or an infeasible pose section (ScenePoseSampler).
        """
        if config.augmentation.flip:
            raise ConfigError(
                f"{config.source}: augmentation.flip: True (expected False: no object class declares a mirror "
                "plane, so flipped images are not sampled)"
            )
        self.config = config
        self.poses = ScenePoseSampler(config, registry)
        self.registry = self.poses.registry
        if backgrounds is None:
            from synthgen.scene.backgrounds import BackgroundLibrary

            backgrounds = BackgroundLibrary(config.background.source, image_set=config.background.image_set)
        self.backgrounds = backgrounds
        preset = RENDER_PRESETS[config.render.preset]
        self.render_settings = RenderSettings(
            preset=config.render.preset,
            samples=int(config.render.samples or preset["samples"]),
            denoise=bool(preset["denoise"]),
        )
        self._folders = {n: str(self.registry.mesh_folder(self.registry.get(n))) for n in config.objects.classes}

    def _camera(self, rng: np.random.Generator) -> np.ndarray:
        cam = self.config.camera
        K = cam.K_array.copy()
        if cam.focal_jitter:
            K[:2, :2] *= 1.0 + rng.uniform(-cam.focal_jitter, cam.focal_jitter)
        if cam.principal_jitter_px:
            K[:2, 2] += rng.uniform(-cam.principal_jitter_px, cam.principal_jitter_px, 2)
        return K

    def _lights(self, rng: np.random.Generator, centroid: np.ndarray) -> tuple[tuple[LightSpec, ...], float]:
        cfg = self.config.lighting
        pole = -centroid / np.linalg.norm(centroid)  # from the objects toward the camera
        e1 = np.cross(pole, [0.0, 1.0, 0.0])
        e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-6 else np.array([1.0, 0.0, 0.0])
        e2 = np.cross(pole, e1)
        lights = []
        for _ in range(int(rng.integers(cfg.count[0], cfg.count[1] + 1))):
            el = np.radians(rng.uniform(*cfg.elevation_deg))
            az = rng.uniform(0, 2 * np.pi)
            direction = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * pole
            position = centroid + rng.uniform(*cfg.distance_m) * direction
            kelvin = float(rng.uniform(*cfg.color_temperature_k))
            lights.append(
                LightSpec(
                    position=tuple(float(x) for x in position),
                    power_w=float(rng.uniform(*cfg.intensity_w)),
                    color=color_temperature_to_rgb(kelvin),
                    radius_m=0.03,
                    color_temperature_k=kelvin,
                )
            )
        return tuple(lights), float(rng.uniform(*cfg.ambient))

    def _material(self, rng: np.random.Generator) -> MaterialSpec:
        m = self.config.materials
        return MaterialSpec(
            hue_shift=float(rng.uniform(-m.hue_jitter, m.hue_jitter)),
            saturation_scale=float(rng.uniform(1 - m.saturation_jitter, 1 + m.saturation_jitter)),
            value_scale=float(rng.uniform(1 - m.value_jitter, 1 + m.value_jitter)),
            roughness=float(rng.uniform(*m.roughness)),
            specular=float(rng.uniform(*m.specular)),
        )

    def _augmentation(self, rng: np.random.Generator) -> AugmentSpec:
        a = self.config.augmentation
        shift = int(np.floor(a.shift_px))
        return AugmentSpec(
            shift_px=(int(rng.integers(-shift, shift + 1)), int(rng.integers(-shift, shift + 1))),
            rotate_deg=float(rng.uniform(-a.rotate_deg, a.rotate_deg)),
            contrast=float(rng.uniform(*a.contrast)),
            saturation=float(rng.uniform(*a.saturation)),
            hue=float(rng.uniform(-a.hue, a.hue)),
            exposure_stops=float(rng.uniform(*a.exposure_stops)),
            noise_std=float(a.noise_std),
            noise_seed=int(rng.integers(0, 2**31 - 1)),
            blur_sigma_px=float(rng.uniform(*a.blur_sigma_px)),
            flip=a.flip,  # False: refused in __init__ (and when the scene file is read)
        )

    def _exposure(self, rng: np.random.Generator) -> ExposureSpec:
        e = self.config.exposure
        if e.mode == "off":
            return ExposureSpec(mode="off", target_brightness=float(e.target_brightness), highlight_percentile=None)
        return ExposureSpec(
            mode=e.mode,
            target_brightness=float(e.target_brightness),
            offset_stops=float(rng.uniform(*e.offset_stops)),
            highlight_percentile=e.highlight_percentile,
            highlight_level=float(e.highlight_level),
            highlight_max_stops=float(e.highlight_max_stops),
            shoulder_knee=e.shoulder_knee,
        )

    def _augmentation_keeps_in_view(self, K: np.ndarray, placed: list[PlacedObject], aug: AugmentSpec) -> bool:
        """Eq. 3.12 must hold in the final image: re-check min_in_view after shift and rotation,
        with the augmented K and poses the annotations will use (augmented_camera_and_poses)."""
        cam = self.config.camera
        K_new, poses = augmented_camera_and_poses(K, [(p.R, p.t) for p in placed], aug)
        for p, (R, t) in zip(placed, poses, strict=True):
            g = self.poses.geometries[p.name]
            # Kept: the annotation of this image asks for the same silhouettes (synthgen.finish.annotate).
            sil = silhouette(g.vertices, g.faces, R, t, K_new, (cam.width, cam.height), g.closed, keep=True)
            if sil.in_view_fract < self.config.pose.min_in_view:
                return False
        return True

    def sample(self, shard: int, index: int) -> SceneSpec:
        """The SceneSpec of sample `index` of `shard` (a pure function of its arguments)."""
        cfg = self.config
        seed = cfg.seed
        K = self._camera(_stream(seed, shard, index, _CAMERA))
        bounds = {n: replace(b, K=tuple(map(tuple, K))) for n, b in self.poses.bounds.items()}
        placed = sample_scene_poses(
            sample_rng(seed, shard, index), self.poses.geometries, bounds, cfg.objects.classes, cfg.objects.count,
            cfg.pose,
        )  # fmt: skip
        centroid = np.mean([p.t for p in placed], axis=0)
        lights, ambient = self._lights(_stream(seed, shard, index, _LIGHTS), centroid)
        mat_rng = _stream(seed, shard, index, _MATERIALS)
        objects = tuple(
            ObjectSpec(
                instance_id=i + 1,
                class_name=p.name,
                class_id=self.registry.get(p.name).class_id,
                mesh_folder=self._folders[p.name],
                R=tuple(float(x) for x in p.R.reshape(-1)),
                t=tuple(float(x) for x in p.t),
                material=self._material(mat_rng),
            )
            for i, p in enumerate(placed)
        )
        background = self.backgrounds.choose(
            _stream(seed, shard, index, _BACKGROUND), cfg.background.procedural_fraction
        )
        aug_rng = _stream(seed, shard, index, _AUGMENT)
        augmentation = AugmentSpec()
        for _ in range(_AUGMENT_TRIES):
            candidate = self._augmentation(aug_rng)
            if self._augmentation_keeps_in_view(K, placed, candidate):
                augmentation = candidate
                break
        else:  # keep the colour changes, drop the geometric ones
            augmentation = replace(candidate, shift_px=(0, 0), rotate_deg=0.0)
        return SceneSpec(
            camera=CameraSpec(cfg.camera.width, cfg.camera.height, tuple(float(x) for x in K.reshape(-1))),
            objects=objects,
            lights=lights,
            ambient=ambient,
            background=background if isinstance(background, BackgroundSpec) else BackgroundSpec(),
            augmentation=augmentation,
            render=self.render_settings,
            seed_path=(seed, shard, index),
            exposure=self._exposure(_stream(seed, shard, index, _EXPOSURE)),
        )
