"""What the recorded config says about its classes: their geometry and Eq. 3.12 bounds.

Used by the checks of synthgen's own samples (checks.own_sample): `bounds` tests each
stored translation with `check_translation_bounds`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from synthgen.inspect.checks.report import CheckReport
from synthgen.scene.config import ConfigError, SceneConfig

__all__ = ["ConfigClasses", "check_translation_bounds"]

_BOUNDS_TOL_M = 1e-7  # 0.1 micrometre: float noise of mm on disk and of undoing Rz, nothing more


class ConfigClasses:
    """Per-class geometry and Eq. 3.12 bounds of the recorded config, built once per class.

    Building it loads the config's classes from the asset registry (objects.asset_dirs);
    when that fails, a `manifest` failure says so and `usable` is False.

    Attributes:
        by_id: obj_id -> class name, for every class of the config.
    """

    def __init__(self, config: SceneConfig, report: CheckReport):
        self.config, self.report = config, report
        self._registry = None
        self._geometry: dict[str, Any] = {}
        self._bounds: dict[str, Any] = {}
        self._broken: dict[str, str] = {}
        self.by_id: dict[int, str] = {}
        try:
            from synthgen.assets.registry import load_registry

            self._registry = load_registry(config.objects.asset_dirs)
            for name in config.objects.classes:
                self.by_id[self._registry.get(name).class_id] = name
        except (OSError, ValueError, KeyError) as exc:
            message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
            report.add(
                "manifest",
                f"cannot load the classes {list(config.objects.classes)} from the asset registry ({message}); "
                "obj_ids, bounds, in_view, mask and gt_info were not checked (pass the asset folders the "
                "dataset was rendered with: objects.asset_dirs)",
            )

    @property
    def usable(self) -> bool:
        """Whether the registry loaded: obj_ids, bounds and geometry can be checked."""
        return self._registry is not None

    def geometry(self, name: str):
        """ObjectGeometry of a class, or None when it cannot be built (reported once)."""
        if name in self._broken or self._registry is None:
            return None
        if name not in self._geometry:
            from synthgen.scene.poses import object_geometry

            try:
                self._geometry[name] = object_geometry(self._registry, name)
            except (OSError, ValueError, KeyError) as exc:
                self._broken[name] = str(exc)
                self.report.add(
                    "manifest",
                    f"class {name!r}: cannot build its mesh ({exc}); in_view, mask and gt_info of its instances "
                    "were not checked",
                )
                return None
        return self._geometry[name]

    def bounds(self, name: str):
        """(TranslationBounds or None, error message or None) of a class for the config's camera."""
        if name not in self._bounds:
            from synthgen.scene.poses import shared_d_zmax, translation_bounds

            geom = self.geometry(name)
            if geom is None:
                self._bounds[name] = (None, "no geometry")
                return self._bounds[name]
            pose, camera = self.config.pose, self.config.camera
            d_zmax = None
            if pose.z is None and pose.z_far == "shared":  # Eq. 3.12's one d_zmax comes from every class
                geometries = {c: self.geometry(c) for c in self.config.objects.classes}
                if any(g is None for g in geometries.values()):
                    self._bounds[name] = (None, "no geometry of every class for the shared far depth")
                    return self._bounds[name]
                d_zmax = shared_d_zmax(pose, camera, geometries)
            try:
                b = translation_bounds(pose, camera, geom, self.config.source, d_zmax)
                self._bounds[name] = (b, None)
            except ConfigError as exc:
                self._bounds[name] = (None, str(exc))
        return self._bounds[name]


def check_translation_bounds(bounds, t: np.ndarray, K0: np.ndarray, rotate_deg: float) -> str | None:
    """Whether a stored (final) translation came from the Eq. 3.12 bounds; None if so, else why.

    The sampler draws t0 inside `bounds` (poses.translation_bounds of the recorded config
    for the class, with K replaced by the sample's pre-augmentation K0: the config's K
    after intrinsics jitter, recorded as spec.camera.K) and the augmentation then turns
    the camera about its optical axis: t = Rz t0, K = K0 with (cx, cy) shifted
    (sampler.augmented_camera_and_poses). This undoes the rotation, t0 = Rz^T t, and
    tests `bounds.contains(t0)` to 0.1 micrometre:

    - box mode: the literal x, y and z intervals of pose.x / pose.y / pose.z;
    - frustum mode: z inside the z bounds (pose.z, or [d_zmin, d_zmax] derived from the
      geometry; z is unchanged by Rz) and the model origin projecting inside the
      pre-augmentation image with K0: u, v of K0 t0 / z in [-0.5, W - 0.5] x [-0.5, H - 0.5].

    The origin is not required to project inside the final image: an in-plane rotation
    about the principal point or a shift may carry an origin near the border a few pixels
    out while the object keeps in_view_fract >= min_in_view (which `in_view` checks on the
    final image).

    Args:
        bounds: poses.TranslationBounds of the class (any K; K0 replaces it).
        t: (3,) final translation, metres.
        K0: (3, 3) pre-augmentation intrinsics.
        rotate_deg: the applied in-plane rotation (spec.augmentation.rotate_deg).
    """
    from synthgen.core.geometry import rotation_about_optical_axis

    Rz = rotation_about_optical_axis(rotate_deg)
    t0 = Rz.T @ np.asarray(t, dtype=np.float64)
    b = dataclasses.replace(bounds, K=tuple(tuple(float(v) for v in row) for row in np.asarray(K0)))
    if b.contains(t0, tol=_BOUNDS_TOL_M):
        return None
    (xl, xh), (yl, yh) = b.lateral(float(t0[2]))
    mm = lambda lo, hi: f"[{lo * 1000:.3f}, {hi * 1000:.3f}]"
    what = "box" if b.mode == "box" else f"frustum at z = {t0[2] * 1000:.3f} mm"
    return (
        f"translation before the in-plane rotation (Rz^T t, rotate_deg {rotate_deg:.4g}) = "
        f"({t0[0] * 1000:.3f}, {t0[1] * 1000:.3f}, {t0[2] * 1000:.3f}) mm is outside the Eq. 3.12 bounds "
        f"({b.mode} mode): z in {mm(*b.z)}, x in {mm(xl, xh)}, y in {mm(yl, yh)} mm ({what})"
    )
