"""`synthgen check`: verify a rendered dataset against its manifest, its config and its meshes.

The public name is `synthgen.qa.check_dataset` (`from synthgen.qa import check_dataset`);
this module holds the checks. Every check has a stable short name (`CHECKS`); a failure
names the shard (its path relative to the dataset folder), the sample key and the
instance (0-based index into the sample's gt.json list) where it applies. The manifest
files are read through synthgen.dataset.manifest.

    manifest      DIR/dataset.json exists, parses, has the format fields, was written by
                  this format version, its config rebuilds into a SceneConfig whose hash is
                  the recorded config_hash, its shards are the ones the config plans, its
                  state is "complete", and no shard-*.tar on disk is missing from it.
    checksum      every listed shard exists, with the manifest's byte size and sha256.
    key_to_shard  every key of DIR[/split]/key_to_shard.json is in the shard of that index
                  (the NNNNNN of shard-NNNNNN.tar) and in no other; every key of a shard is
                  in key_to_shard.json; no key is in two shards (of any split); each shard
                  holds the keys and sample count its manifest record lists.
    decode        every sample decodes (image, depth, camera, gt, gt_info, both masks;
                  synthgen.dataset.shards.decode_sample), the image (and depth) are
                  camera.width x camera.height of the recorded config, depth is present
                  when output.depth, there is one mask, visible mask and gt_info per gt
                  instance, every obj_id is a class of the config, every R is a rotation.
    spec          the sample's recorded SceneSpec (KEY.synthgen.json) agrees with its BOP
                  annotations: cam_K = spec K with (cx, cy) shifted by the augmentation,
                  each gt pose = (Rz R, Rz t) of the spec's object, same classes
                  (sampler.augmented_camera_and_poses, to 1e-9).
    bounds        each translation lies in the Eq. 3.12 bounds of the recorded config (see
                  `check_translation_bounds` for exactly what is tested).
    in_view       in_view_fract >= pose.min_in_view, recomputed from the registry mesh
                  (welded, as the sampler uses it), the stored final pose and the stored
                  final K (synthgen.core.silhouette), not read back from the annotations.
    mask          the stored full mask (mask.json) matches the projected mesh
                  (Silhouette.image_mask()) with IoU >= MASK_MIN_IOU, and the visible mask
                  (mask_visib.json) lies inside the full mask.
    gt_info       the stored gt_info equals BOP's definitions recomputed here:
                  px_count_visib = mask_visib.sum(), bbox_visib from mask_visib,
                  px_count_all and bbox_obj from the recomputed full silhouette on its
                  unbounded canvas, visib_fract = px_count_visib / px_count_all (to 1e-9),
                  px_count_valid = (mask & depth > 0).sum() when depth is stored; an
                  instance with px_count_visib 0 has bbox_obj = bbox_visib = [-1, -1, -1, -1]
                  (calc_gt_info computes a box only when px_count_visib > 0).

Without a scene config (a bop-webdataset from elsewhere: dataset.json with config null,
as `synthgen import-bop` writes it, or no dataset.json at all, the shards then found by
globbing shard-*.tar) the checks that need only the dataset's own models
(DIR/models/obj_XXXXXX.ply, BOP, mm), poses and cameras run, and `spec` and `bounds` are
reported as not applicable (CheckReport.not_applicable; likewise manifest and checksum
without dataset.json, in_view without `min_in_view`, mask and gt_info when no sample has
those members), never as failures:

    decode        the sample decodes, the image is the size its camera.json states (when it
                  states "width" and "height"; else BOP's DIR/camera.json, if any; each
                  image may have its own size), cam_K, R and t are finite, R is a rotation
                  to shards.ROTATION_ATOL (1e-2 in |R R^T - I| and |det R - 1|: BOP's
                  6-decimal rotations are within 2.6e-6 of one, LM-O's within 3.1e-4 from
                  their sources; import-bop stores the nearest rotation anyway), every
                  obj_id has a readable model.
                  A camera.json with BOP's cam_R_w2c / cam_t_w2c has both, R a rotation
                  likewise. A DIR/models_eval (BOP's evaluation meshes) lists the objects of
                  DIR/models, each with its PLY; masks are checked against DIR/models.
    in_view       in_view_fract >= `min_in_view` (`synthgen check --min-in-view`), only
                  when given; from the model, pose and K as above.
    mask          mask_visib lies inside mask (exactly: BOP's calc_gt_masks makes both from
                  one render); mask matches our silhouette of the model to the tolerance below.
    gt_info       what BOP's calc_gt_info defines, on the other tool's own render and depth
                  test (visible = rendered distance within 15 mm of the sensor's, or no
                  sensor depth), so not what an id map would give: visib_fract =
                  px_count_visib / px_count_all to 1e-6 (BOP computes it from the two);
                  px_count_visib against mask_visib.sum() and px_count_valid against the
                  mask pixels with depth > 0 (when depth is stored), each to the count
                  tolerance below of that mask (calc_gt_info and calc_gt_masks render
                  separately, possibly with different renderers); px_count_all and bbox_obj
                  against our silhouette, bbox_visib against mask_visib, to the tolerances
                  below; when px_count_visib is 0, bbox_obj and bbox_visib must be
                  [-1, -1, -1, -1], BOP's value, and no box is recomputed.

The tolerance. Another renderer's masks differ from our pixel-centre silhouette at edge
pixels: sub-pixel rasterisation and anti-aliased masks thresholded at some coverage flip
pixels whose centres lie within ~0.71 px (half a pixel diagonal) of the true edge, and no
others (a pixel farther from every edge is wholly inside or outside). tests/test_qa.py
measures it on a box whose masks come from an independent rasteriser (convex hull of the
projected corners, 4x4 samples per pixel, mask = coverage >= 0.5) over 40 random poses,
30-200 px across: IoU 0.971-0.999, px_count_all differing by up to 2.9 % of the count but
at most 1/6 of the silhouette's perimeter pixels (P, the silhouette pixels with an
8-neighbour outside it), bbox x, y within 1 px and w, h within 2 px (bop_toolkit's
calc_2d_bbox writes w = x_max - x_min, ours x_max - x_min + 1, and the extreme pixel may
flip). So:

    mask          every differing pixel lies in the 1-px band on either side of our
                  silhouette's edge (an 8-neighbour of the other value), and IoU >=
                  FOREIGN_MASK_MIN_IOU (0.9) unless the differing pixels are no more than P'
                  (our in-image mask's edge pixels: one layer of them; a thin or small mask's
                  IoU falls below 0.9 from edge pixels alone); a mask moved by 2 px or more
                  fails the band test. BOP's OpenGL renderer samples pixel i at u = i + 0.5
                  (renderer_vispy's projection puts u at window x = u, GL samples x + 0.5): a
                  half-pixel shift, inside the band (tests/test_bop_real_layouts.py measures
                  it on 150 poses: differing pixels <= 0.6 P', IoU >= 0.92, boxes within 1 px).
    counts        px_count_all within max(FOREIGN_COUNT_REL_TOL (2 %) of ours,
                  FOREIGN_COUNT_EDGE_FRACTION (0.5) x P): half the perimeter is what a
                  renderer biased by half a pixel along the whole edge would add or lose,
                  three times the worst case measured; 2 % covers large objects. The same
                  rule, with P of mask_visib or of mask, for px_count_visib and px_count_valid.
    bbox_obj      each of x, y, w, h within FOREIGN_BBOX_TOL_PX (2) of our silhouette's box
                  in BOP's convention (calc_2d_bbox: w = x_max - x_min; synthgen writes
                  x_max - x_min + 1, 1 px off, also accepted).
    bbox_visib    likewise against the box of mask_visib: x, y within 1 px, w, h within 2.

The per-sample checks (decode .. gt_info) cost one silhouette per instance (a few ms);
`max_samples` bounds them. The dataset-wide checks (manifest, checksum, key_to_shard)
always cover every shard.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.dataset.manifest import (
    FORMAT,
    FORMAT_VERSION,
    SHARD_GLOB,
    key_to_shard_path,
    manifest_path,
    read_key_to_shard,
    read_manifest,
    shard_index,
    shard_relpath,
)
from synthgen.scene.config import (
    AugmentationConfig,
    BackgroundConfig,
    CameraConfig,
    ExposureConfig,
    LightingConfig,
    MaterialsConfig,
    ObjectsConfig,
    OutputConfig,
    PoseConfig,
    RenderConfig,
    SceneConfig,
)

__all__ = [
    "CHECKS",
    "FOREIGN_BBOX_TOL_PX",
    "FOREIGN_COUNT_EDGE_FRACTION",
    "FOREIGN_COUNT_REL_TOL",
    "FOREIGN_MASK_MIN_IOU",
    "MASK_MIN_IOU",
    "NO_BOX",
    "CheckReport",
    "Failure",
    "check_dataset",
    "check_translation_bounds",
    "config_from_manifest",
]

CHECKS = ("manifest", "checksum", "key_to_shard", "decode", "spec", "bounds", "in_view", "mask", "gt_info")
MASK_MIN_IOU = 0.99
FOREIGN_MASK_MIN_IOU = 0.9
FOREIGN_COUNT_REL_TOL = 0.02
FOREIGN_BBOX_TOL_PX = 2
FOREIGN_COUNT_EDGE_FRACTION = 0.5
NO_BOX = (-1, -1, -1, -1)  # BOP's bbox_obj and bbox_visib of an instance with px_count_visib 0
_BOUNDS_TOL_M = 1e-7  # 0.1 micrometre: float noise of mm on disk and of undoing Rz, nothing more
_SPEC_TOL = 1e-9
_SECTIONS: dict[str, type] = {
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


# ----------------------------------------------------------------------------- report


@dataclass(frozen=True)
class Failure:
    """One failed check.

    Attributes:
        shard: the shard's path relative to the dataset folder ("shard-000000.tar",
            "train/shard-000001.tar"), or None for a dataset-wide failure.
        key: the sample key, or None.
        instance: 0-based index of the instance in the sample's gt.json, or None.
        check: one of CHECKS.
        message: what is wrong and, where it helps, how to fix it.
    """

    shard: str | None
    key: str | None
    instance: int | None
    check: str
    message: str

    def line(self) -> str:
        """One human-readable line: `[check] shard key instance i: message`."""
        where = [w for w in (self.shard, self.key) if w]
        if self.instance is not None:
            where.append(f"instance {self.instance}")
        return f"[{self.check}] " + (" ".join(where) + ": " if where else "") + self.message


@dataclass
class CheckReport:
    """What `check_dataset` (synthgen.qa.check_dataset) found.

    Attributes:
        path: the dataset folder.
        failures: every failed check, in the order found.
        checked_samples: samples that went through the per-sample checks.
        checked_shards: shards listed in the manifest (checksum and key_to_shard cover all).
        total_samples: samples found in the readable shards.
        max_samples: the limit the per-sample checks ran under (None: all samples).
        not_applicable: check name -> why it does not apply (e.g. spec and bounds of a
            dataset without a scene config); these are not failures.
    """

    path: str
    failures: list[Failure] = field(default_factory=list)
    checked_samples: int = 0
    checked_shards: int = 0
    total_samples: int = 0
    max_samples: int | None = None
    not_applicable: dict[str, str] = field(default_factory=dict)

    @property
    def applied(self) -> list[str]:
        """The checks that ran: CHECKS less the not-applicable ones."""
        return [c for c in CHECKS if c not in self.not_applicable]

    def skip(self, check: str, why: str) -> None:
        """Mark a check not applicable to this dataset (not a failure), saying why."""
        if check not in CHECKS:
            raise ValueError(f"unknown check {check!r} (expected one of {', '.join(CHECKS)})")
        self.not_applicable.setdefault(check, why)

    @property
    def ok(self) -> bool:
        """True when no check failed."""
        return not self.failures

    @property
    def exit_code(self) -> int:
        """The exit status of `synthgen check`: 0 when ok, 1 otherwise."""
        return 0 if self.ok else 1

    def add(
        self, check: str, message: str, shard: str | None = None, key: str | None = None, instance: int | None = None
    ) -> None:
        """Record one failure (check must be one of CHECKS)."""
        if check not in CHECKS:
            raise ValueError(f"unknown check {check!r} (expected one of {', '.join(CHECKS)})")
        self.failures.append(Failure(shard, key, instance, check, message))

    def counts(self) -> dict[str, int]:
        """Failures per check name (only checks that failed)."""
        out: dict[str, int] = {}
        for f in self.failures:
            out[f.check] = out.get(f.check, 0) + 1
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for `synthgen check --json`)."""
        return {
            "path": self.path,
            "ok": self.ok,
            "checked_samples": self.checked_samples,
            "checked_shards": self.checked_shards,
            "total_samples": self.total_samples,
            "max_samples": self.max_samples,
            "checks": self.applied,
            "not_applicable": dict(self.not_applicable),
            "failure_counts": self.counts(),
            "failures": [dataclasses.asdict(f) for f in self.failures],
        }

    def text(self, max_failures: int | None = 200) -> str:
        """Human-readable report: a summary line, then one line per failure (first `max_failures`)."""
        scope = f"{self.checked_samples} of {self.total_samples} samples in {self.checked_shards} shards"
        na = [f"  not applicable: {c} ({why})" for c, why in self.not_applicable.items()]
        if not self.failures:
            return "\n".join([f"{self.path}: OK ({scope} checked: {', '.join(self.applied)})", *na])
        counts = ", ".join(f"{c} {n}" for c, n in self.counts().items())
        lines = [f"{self.path}: FAILED, {len(self.failures)} failures ({counts}); {scope} checked", *na]
        shown = self.failures if max_failures is None else self.failures[:max_failures]
        lines += ["  " + f.line() for f in shown]
        if len(shown) < len(self.failures):
            lines.append(f"  ... {len(self.failures) - len(shown)} more (synthgen check --json lists all)")
        return "\n".join(lines)


# ----------------------------------------------------------------------------- config


def _tuples(value: Any) -> Any:
    """JSON lists back into the tuples the config dataclasses hold (recursively)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _build(cls: type, data: Any, where: str, sections: dict[str, type] | None = None) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"dataset.json: {where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(
            f"dataset.json: {where}: unknown field(s) {unknown} (expected only {sorted(fields)}; "
            "written by a newer synthgen?)"
        )
    missing = [
        name
        for name, f in fields.items()
        if name not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ValueError(f"dataset.json: {where}: missing field(s) {missing}")
    kwargs = {}
    for name, value in data.items():
        if sections and name in sections:
            kwargs[name] = _build(sections[name], value, f"{where}.{name}")
        else:
            kwargs[name] = _tuples(value)
    return cls(**kwargs)


def config_from_manifest(data: dict[str, Any]) -> SceneConfig:
    """The SceneConfig whose `pipeline.recorded_config` a manifest records as "config".

    The manifest holds the resolved, already validated config, so the dataclasses are
    rebuilt directly (lists become tuples again) rather than re-parsed from YAML;
    `pipeline.config_hash` of the result equals the manifest's config_hash for a
    faithful rebuild. A manifest written before the exposure model has no "exposure"
    section: its images were not exposed, so it rebuilds with exposure mode "off".

    Raises:
        ValueError: naming the section and field that is unknown, missing or not a mapping.
    """
    config = _build(SceneConfig, data, "config", _SECTIONS)
    if isinstance(data, dict) and "exposure" not in data:
        config = dataclasses.replace(config, exposure=_LEGACY_EXPOSURE)
    return config


# What a manifest without an exposure section was rendered with: the render as it was.
_LEGACY_EXPOSURE = ExposureConfig(mode="off", offset_stops=(0.0, 0.0), shoulder_knee=None)


# ----------------------------------------------------------------------------- geometry


class _Classes:
    """Per-class geometry and Eq. 3.12 bounds of the recorded config, built once per class."""

    def __init__(self, config: SceneConfig, report: CheckReport):
        self.config, self.report = config, report
        self._registry = None
        self._registry_error: str | None = None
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
            self._registry_error = str(message)
            report.add(
                "manifest",
                f"cannot load the classes {list(config.objects.classes)} from the asset registry ({message}); "
                "obj_ids, bounds, in_view, mask and gt_info were not checked (pass the asset folders the "
                "dataset was rendered with: objects.asset_dirs)",
            )

    @property
    def usable(self) -> bool:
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
            from synthgen.scene.config import ConfigError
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


# ----------------------------------------------------------------------------- per sample


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int((a | b).sum())
    return int((a & b).sum()) / union if union else 1.0


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6)


def _spec_camera_and_augmentation(synthgen: dict) -> tuple[np.ndarray, dict, list[dict]]:
    """(pre-augmentation K (3, 3), augmentation dict, spec objects) from KEY.synthgen.json."""
    spec = synthgen["spec"]
    K0 = np.asarray(spec["camera"]["K"], dtype=np.float64).reshape(3, 3)
    aug = spec.get("augmentation") or {}
    return K0, aug, list(spec.get("objects") or [])


def _check_spec(report, rel, key, sample, K0, aug, spec_objects, class_names) -> None:
    """cam_K and the gt poses are the recorded SceneSpec after its recorded augmentation."""
    from synthgen.scene.sampler import augmented_camera_and_poses
    from synthgen.scene.spec import AugmentSpec

    shift = tuple(int(v) for v in aug.get("shift_px", (0, 0)))
    augment = AugmentSpec(shift_px=shift, rotate_deg=float(aug.get("rotate_deg", 0.0)))
    if aug.get("flip"):
        report.add("spec", "flipped samples are not supported by synthgen check (the sampler never flips)", rel, key)
        return
    if len(spec_objects) != len(sample["poses"]):
        report.add(
            "spec", f"synthgen.json spec has {len(spec_objects)} objects, gt.json {len(sample['poses'])}", rel, key
        )
        return
    drawn = [(np.asarray(o["R"], float).reshape(3, 3), np.asarray(o["t"], float).reshape(3)) for o in spec_objects]
    K_expected, poses = augmented_camera_and_poses(K0, drawn, augment)
    if not np.allclose(K_expected, sample["K"], rtol=0, atol=_SPEC_TOL):
        report.add(
            "spec",
            f"camera.json cam_K {np.round(sample['K'].reshape(-1), 6).tolist()} is not spec.camera.K shifted by "
            f"shift_px {list(shift)}: {np.round(K_expected.reshape(-1), 6).tolist()}",
            rel,
            key,
        )
    for i, ((R_exp, t_exp), (R, t), o) in enumerate(zip(poses, sample["poses"], spec_objects, strict=True)):
        if not (np.allclose(R, R_exp, rtol=0, atol=_SPEC_TOL) and np.allclose(t, t_exp, rtol=0, atol=_SPEC_TOL)):
            report.add(
                "spec",
                f"gt.json pose (t = {np.round(t * 1000, 3).tolist()} mm) is not the drawn pose after the augmentation "
                f"(Rz R, Rz t with rotate_deg {augment.rotate_deg:.4g}: t = {np.round(t_exp * 1000, 3).tolist()} mm)",
                rel,
                key,
                i,
            )
        if class_names[i] is not None and o.get("class_name") != class_names[i]:
            report.add(
                "spec", f"gt.json obj_id is class {class_names[i]!r}, the spec has {o.get('class_name')!r}", rel, key, i
            )


def _gt_info_mismatches(stored: Any, expected: dict[str, Any]) -> list[str]:
    if not isinstance(stored, dict):
        return [f"expected a JSON object, got {type(stored).__name__}"]
    out = []
    for name, want in expected.items():
        if name not in stored:
            out.append(f"{name} missing (recomputed: {want})")
            continue
        have = stored[name]
        if name == "visib_fract":
            ok = isinstance(have, int | float) and abs(float(have) - want) <= 1e-9
        elif name.startswith("bbox"):
            ok = have == want
        else:
            ok = have == want
        if not ok:
            out.append(f"{name} {have} (recomputed: {want})")
    return out


def _check_sample(
    report: CheckReport,
    config: SceneConfig,
    classes: _Classes | None,
    rel: str,
    key: str,
    members: dict[str, bytes],
    min_in_view: float | None = None,
) -> None:
    from synthgen.core.silhouette import mask_bbox, silhouette
    from synthgen.dataset.shards import ShardError, decode_sample

    try:
        sample = decode_sample(members, source=f"{rel}:{key}", key=key)
    except ShardError as exc:
        report.add("decode", str(exc), rel, key, getattr(exc, "instance", None))
        return
    cam = config.camera
    height, width = sample["image"].shape[:2]
    if (width, height) != (cam.width, cam.height):
        report.add("decode", f"image is {width}x{height}, the config's camera is {cam.width}x{cam.height}", rel, key)
        return
    rgb = f"rgb.{config.output.image_format}"
    if rgb not in members:
        report.add("decode", f"no {rgb} (output.image_format is {config.output.image_format!r})", rel, key)
    if config.output.depth and sample["depth"] is None:
        report.add("decode", "no depth.png although output.depth is true", rel, key)
    n = len(sample["poses"])
    class_names: list[str | None] = [None] * n
    for i, (obj_id, (R, _)) in enumerate(zip(sample["obj_ids"], sample["poses"], strict=True)):
        if not _is_rotation(R):
            report.add("decode", f"cam_R_m2c {np.round(R.reshape(-1), 6).tolist()} is not a rotation", rel, key, i)
        if classes is not None and classes.usable:
            if obj_id not in classes.by_id:
                report.add(
                    "decode", f"obj_id {obj_id} is not a class of this dataset (ids {classes.by_id})", rel, key, i
                )
            else:
                class_names[i] = classes.by_id[obj_id]
    ours = sample["synthgen"]
    K0, aug = None, {}
    if ours is None:
        report.add("spec", "no synthgen.json: the augmentation cannot be undone, bounds not checked", rel, key)
    else:
        try:
            K0, aug, spec_objects = _spec_camera_and_augmentation(ours)
            _check_spec(report, rel, key, sample, K0, aug, spec_objects, class_names)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            report.add("spec", f"synthgen.json: malformed spec ({exc!r}); bounds not checked", rel, key)
            K0 = None
    if classes is None or not classes.usable:
        return
    K = sample["K"]
    depth = sample["depth"]
    for i, name in enumerate(class_names):
        if name is None:
            continue
        R, t = sample["poses"][i]
        if K0 is not None and not aug.get("flip"):
            bounds, why = classes.bounds(name)
            if bounds is None:
                report.add("bounds", f"the recorded config gives no bounds for {name!r}: {why}", rel, key, i)
            else:
                problem = check_translation_bounds(bounds, t, K0, float(aug.get("rotate_deg", 0.0)))
                if problem:
                    report.add("bounds", problem, rel, key, i)
        geom = classes.geometry(name)
        if geom is None or not _is_rotation(R):
            continue
        try:
            sil = silhouette(geom.vertices, geom.faces, R, t, K, (width, height), geom.closed)
        except ValueError as exc:
            report.add("in_view", f"no silhouette under the stored pose: {exc}", rel, key, i)
            continue
        bound = config.pose.min_in_view if min_in_view is None else min_in_view
        if sil.in_view_fract < bound - 1e-12:
            which = "pose.min_in_view" if min_in_view is None else "--min-in-view"
            report.add(
                "in_view",
                f"in_view_fract {sil.in_view_fract:.4f} < {which} {bound} "
                f"({sil.px_count_in_image} of {sil.px_count_all} silhouette pixels inside the image)",
                rel,
                key,
                i,
            )
        full = sil.image_mask()
        stored, visib = sample["masks"][i], sample["masks_visib"][i]
        iou = _iou(stored, full)
        if iou < MASK_MIN_IOU:
            report.add(
                "mask",
                f"mask.json differs from the projected mesh: IoU {iou:.4f} < {MASK_MIN_IOU} "
                f"({int(stored.sum())} stored vs {int(full.sum())} projected pixels)",
                rel,
                key,
                i,
            )
        outside = int((visib & ~stored).sum())
        if outside:
            report.add("mask", f"mask_visib.json has {outside} pixels outside mask.json", rel, key, i)
        px_visib = int(visib.sum())
        expected: dict[str, Any] = {
            "bbox_obj": list(sil.bbox()) if px_visib else list(NO_BOX),  # BOP: no box without a visible pixel
            "bbox_visib": list(mask_bbox(visib)),
            "px_count_all": sil.px_count_all,
            "px_count_visib": px_visib,
            "visib_fract": px_visib / sil.px_count_all if sil.px_count_all else 0.0,
        }
        if depth is not None:
            expected["px_count_valid"] = int((stored & (depth > 0)).sum())
        problems = _gt_info_mismatches(sample["gt_info"][i], expected)
        if problems:
            report.add("gt_info", "; ".join(problems), rel, key, i)


# ----------------------------------------------------------------------------- without a scene config


def _edge_band(mask: np.ndarray, border_is_edge: bool) -> np.ndarray:
    """Pixels with an 8-neighbour of the other value: the 1-px band on both sides of the mask's edge.

    Args:
        mask: (h, w) bool.
        border_is_edge: pad with False (a silhouette on its own canvas) rather than by
            replicating the border (a mask clipped to the image, whose border is no edge).
    """
    band = np.zeros_like(mask)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return band
    cols = np.flatnonzero(mask.any(axis=0))
    # Only pixels within 1 px of a set pixel can be in the band: work on that window (a 640 x 480
    # image holds an object of a few thousand pixels), whose margin rows and columns are unset
    # unless they are the array's own border, so padding the window pads as the whole would.
    r0, r1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, mask.shape[0])
    c0, c1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, mask.shape[1])
    band[r0:r1, c0:c1] = _window_band(mask[r0:r1, c0:c1], border_is_edge)
    return band


def _window_band(mask: np.ndarray, border_is_edge: bool) -> np.ndarray:
    p = np.pad(mask, 1, mode="constant") if border_is_edge else np.pad(mask, 1, mode="edge")
    h, w = mask.shape
    any_in = np.zeros_like(mask)
    any_out = np.zeros_like(mask)
    for dy in range(3):
        for dx in range(3):
            s = p[dy : dy + h, dx : dx + w]
            any_in |= s
            any_out |= ~s
    return any_in & any_out


def _check_models_eval(root: Path, report: CheckReport) -> None:
    """DIR/models_eval (BOP's evaluation meshes, as import-bop copies them), when there is one, holds a
    PLY for every object of DIR/models/models_info.json and lists the same objects. Masks and gt_info
    are checked against DIR/models, the meshes BOP rendered them from."""
    folder = root / "models_eval"
    if not folder.is_dir():
        return
    try:
        ids = sorted(int(k) for k in json.loads((root / "models" / "models_info.json").read_text()))
        eval_ids = sorted(int(k) for k in json.loads((folder / "models_info.json").read_text()))
    except (OSError, ValueError, TypeError) as exc:
        report.add("decode", f"{folder}: models_info.json of models/ or models_eval/ unreadable ({exc})")
        return
    missing = [i for i in eval_ids if not (folder / f"obj_{i:06d}.ply").is_file()]
    if eval_ids != ids or missing:
        report.add(
            "decode",
            f"{folder}: lists objects {eval_ids} (PLY missing for {missing}), models/ lists {ids} (expected the "
            "same objects, each with its obj_XXXXXX.ply; remove a stale models_eval/)",
        )


class _Models:
    """The dataset's own BOP models (DIR/models/obj_XXXXXX.ply, mm), read once per obj_id, in metres."""

    def __init__(self, root: Path, report: CheckReport):
        self.folder, self.report = root / "models", report
        self._meshes: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
        self.image_size: tuple[Any, Any] | None = None  # BOP's DIR/camera.json {"width", "height"}, if any
        try:
            camera = json.loads((root / "camera.json").read_text())
            self.image_size = (camera.get("width"), camera.get("height"))
        except (OSError, ValueError, AttributeError):
            pass

    def get(self, obj_id: int, rel: str, key: str, instance: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices (n, 3) metres, faces (m, 3)) of a class, or None (a `decode` failure, once per class)."""
        if obj_id not in self._meshes:
            from synthgen.assets.mesh import read_ply
            from synthgen.dataset.bop_io import MM_PER_M

            path = self.folder / f"obj_{obj_id:06d}.ply"
            try:
                mesh = read_ply(path)
                self._meshes[obj_id] = (np.asarray(mesh.vertices, float) / MM_PER_M, np.asarray(mesh.faces))
            except (OSError, ValueError) as exc:
                self._meshes[obj_id] = None
                self.report.add(
                    "decode",
                    f"obj_id {obj_id}: no readable model {path} ({exc}); its instances' masks, gt_info and "
                    "in_view were not checked (put the dataset's BOP models folder, in mm, at DIR/models)",
                    rel,
                    key,
                    instance,
                )
        return self._meshes[obj_id]


def _check_foreign_sample(
    report: CheckReport,
    models: _Models,
    rel: str,
    key: str,
    members: dict[str, bytes],
    min_in_view: float | None,
    seen: dict[str, int],
) -> None:
    """The checks that need only the models, the poses and the cameras (no scene config).

    `seen` counts the samples that had masks ("mask") and gt_info ("gt_info"), so that a
    dataset without them reports those checks as not applicable.
    """
    from synthgen.core.silhouette import mask_bbox, silhouette
    from synthgen.dataset.shards import ShardError, decode_sample, pose_problem

    try:
        sample = decode_sample(members, source=f"{rel}:{key}", key=key)
    except ShardError as exc:
        report.add("decode", str(exc), rel, key, getattr(exc, "instance", None))
        return
    height, width = sample["image"].shape[:2]
    camera = json.loads(members["camera.json"])
    stated, where = (camera.get("width"), camera.get("height")), "camera.json"
    if not all(isinstance(v, int) for v in stated):
        stated, where = models.image_size, "DIR/camera.json"
    if stated is not None and all(isinstance(v, int) for v in stated) and tuple(stated) != (width, height):
        report.add("decode", f"image is {width}x{height}, {where} states {stated[0]}x{stated[1]}", rel, key)
    K = sample["K"]
    if not np.all(np.isfinite(K)):
        report.add("decode", f"camera.json cam_K {K.reshape(-1).tolist()} has non-finite values", rel, key)
        return
    if "cam_R_w2c" in camera or "cam_t_w2c" in camera:  # the camera's pose in the world (BOP's real scenes)
        names = ("cam_R_w2c", "cam_t_w2c")
        try:
            R_w, t_w = (np.asarray(camera[n], dtype=np.float64) for n in names)
            problem = pose_problem(R_w.reshape(3, 3), t_w.reshape(3), names=names)
        except (KeyError, TypeError, ValueError) as exc:
            problem = f"cam_R_w2c / cam_t_w2c: {exc!r} (expected both: 9 numbers, 3x3 row-major, and 3, mm)"
        if problem:
            report.add("decode", f"camera.json: {problem}", rel, key)
    masks, visibs, infos = sample["masks"], sample["masks_visib"], sample["gt_info"]
    if masks is not None or visibs is not None:
        seen["mask"] += 1
    if infos is not None:
        seen["gt_info"] += 1
    depth = sample["depth"]
    for i, (obj_id, (R, t)) in enumerate(zip(sample["obj_ids"], sample["poses"], strict=True)):
        problem = pose_problem(R, t)  # decode_sample refused these already; kept for callers of other decoders
        if problem:
            report.add("decode", problem, rel, key, i)
            continue
        info = infos[i] if infos is not None else None
        stored = masks[i] if masks is not None else None
        visib = visibs[i] if visibs is not None else None
        if visib is not None and stored is not None:
            outside = int((visib & ~stored).sum())
            if outside:
                report.add("mask", f"mask_visib.json has {outside} pixels outside mask.json", rel, key, i)
        if info is not None:
            _check_foreign_counts(report, rel, key, i, info, visib, stored, depth)
        mesh = models.get(obj_id, rel, key, i)
        if mesh is None:
            continue
        try:
            sil = silhouette(mesh[0], mesh[1], R, t, K, (width, height))
        except ValueError as exc:
            report.add("mask", f"no silhouette under the stored pose: {exc}", rel, key, i)
            continue
        if min_in_view is not None and sil.in_view_fract < min_in_view - 1e-12:
            report.add(
                "in_view",
                f"in_view_fract {sil.in_view_fract:.4f} < --min-in-view {min_in_view} "
                f"({sil.px_count_in_image} of {sil.px_count_all} silhouette pixels inside the image)",
                rel,
                key,
                i,
            )
        if stored is not None:
            ours = sil.image_mask()
            iou = _iou(stored, ours)
            off_edge = int(((stored ^ ours) & ~_edge_band(ours, border_is_edge=False)).sum())
            differing = int((stored ^ ours).sum())
            layer = int((_edge_band(ours, border_is_edge=False) & ours).sum())  # one layer of edge pixels
            if (iou < FOREIGN_MASK_MIN_IOU and differing > layer) or off_edge:
                report.add(
                    "mask",
                    f"mask.json differs from the projected model: IoU {iou:.4f} with {differing} differing pixels "
                    f"(need IoU >= {FOREIGN_MASK_MIN_IOU} or at most the {layer} edge pixels), {off_edge} differing "
                    f"pixels more than 1 px from the silhouette's edge (need 0); {int(stored.sum())} stored vs "
                    f"{int(ours.sum())} projected pixels",
                    rel,
                    key,
                    i,
                )
        if info is not None and isinstance(info, dict):
            problems = []
            tol = _count_tolerance(sil.mask, border_is_edge=True)
            have = info.get("px_count_all")
            if not isinstance(have, int | float) or abs(have - sil.px_count_all) > tol:
                problems.append(
                    f"px_count_all {have} (recomputed: {sil.px_count_all}, tolerance {tol:.0f} px: "
                    f"max({FOREIGN_COUNT_REL_TOL:.0%}, {FOREIGN_COUNT_EDGE_FRACTION} x the edge pixels))"
                )
            box = info.get("bbox_obj")
            if info.get("px_count_visib") == 0:  # BOP: no box without a visible pixel (calc_gt_info)
                for name in ("bbox_obj", "bbox_visib"):
                    if info.get(name) != list(NO_BOX):
                        problems.append(
                            f"{name} {info.get(name)} (px_count_visib is 0: BOP's calc_gt_info writes {list(NO_BOX)})"
                        )
            else:
                want = _bop_box(sil.bbox())
                if not _boxes_near(box, want, FOREIGN_BBOX_TOL_PX, FOREIGN_BBOX_TOL_PX):
                    problems.append(
                        f"bbox_obj {box} (recomputed: {want}, BOP's w = x_max - x_min, to {FOREIGN_BBOX_TOL_PX} px)"
                    )
                if visib is not None and isinstance(info.get("bbox_visib"), list):
                    want_v = _bop_box(mask_bbox(visib))
                    if not _boxes_near(info["bbox_visib"], want_v, 1, 2):
                        problems.append(
                            f"bbox_visib {info['bbox_visib']} (from mask_visib.json: {want_v}, BOP's w = x_max - "
                            "x_min; x, y to 1 px, w, h to 2)"
                        )
            if problems:
                report.add("gt_info", "; ".join(problems), rel, key, i)


def _bop_box(box: tuple[int, int, int, int]) -> list[int]:
    """synthgen's (x, y, w, h) with w = x_max - x_min + 1 in bop_toolkit calc_2d_bbox's w = x_max - x_min."""
    x, y, w, h = box
    return list(NO_BOX) if w < 0 else [x, y, w - 1, h - 1]


def _boxes_near(box: Any, want: list[int], xy_tol: float, wh_tol: float) -> bool:
    """A stored (x, y, w, h) is 4 numbers within xy_tol of want's x, y and wh_tol of its w, h."""
    if not (isinstance(box, list) and len(box) == 4 and all(isinstance(v, int | float) for v in box)):
        return False
    tols = (xy_tol, xy_tol, wh_tol, wh_tol)
    return all(abs(v - w) <= tol for v, w, tol in zip(box, want, tols, strict=True))


def _count_tolerance(mask: np.ndarray, border_is_edge: bool) -> float:
    """How far another renderer's pixel count of this mask may be from it: max(FOREIGN_COUNT_REL_TOL
    of the count, FOREIGN_COUNT_EDGE_FRACTION x its perimeter pixels) (module docstring)."""
    perimeter = int((_edge_band(mask, border_is_edge=border_is_edge) & mask).sum())
    return max(FOREIGN_COUNT_REL_TOL * int(mask.sum()), FOREIGN_COUNT_EDGE_FRACTION * perimeter)


def _check_foreign_counts(
    report, rel, key, i, info: Any, visib: np.ndarray | None, mask: np.ndarray | None, depth: np.ndarray | None
) -> None:
    """gt_info's own counts agree with each other (exactly) and with the stored masks and depth (to the
    edge tolerance: BOP's calc_gt_info and calc_gt_masks render the model in separate runs)."""
    if not isinstance(info, dict):
        report.add("gt_info", f"expected a JSON object, got {type(info).__name__}", rel, key, i)
        return
    problems = []
    px_all, px_visib, fract = info.get("px_count_all"), info.get("px_count_visib"), info.get("visib_fract")
    if visib is not None and isinstance(px_visib, int | float):
        have, tol = int(visib.sum()), _count_tolerance(visib, border_is_edge=False)
        if abs(px_visib - have) > tol:
            problems.append(f"px_count_visib {px_visib} (mask_visib.json has {have} pixels, tolerance {tol:.0f})")
    valid = info.get("px_count_valid")
    if mask is not None and depth is not None and valid is not None:
        have, tol = int((mask & (depth > 0)).sum()), _count_tolerance(mask, border_is_edge=False)
        if not isinstance(valid, int | float) or abs(valid - have) > tol:
            problems.append(f"px_count_valid {valid} (mask.json pixels with depth > 0: {have}, tolerance {tol:.0f})")
    if isinstance(px_all, int | float) and isinstance(px_visib, int | float) and isinstance(fract, int | float):
        want = px_visib / px_all if px_all else 0.0
        if abs(fract - want) > 1e-6:
            problems.append(f"visib_fract {fract} (px_count_visib / px_count_all = {want:.6f})")
    else:
        problems.append(f"px_count_all {px_all!r}, px_count_visib {px_visib!r}, visib_fract {fract!r}: need numbers")
    if problems:
        report.add("gt_info", "; ".join(problems), rel, key, i)


# ----------------------------------------------------------------------------- dataset


def _load_manifest(root: Path, report: CheckReport) -> dict[str, Any] | None:
    try:
        manifest = read_manifest(root)
    except (FileNotFoundError, ValueError) as exc:  # missing, not JSON, not an object: the message names the file
        report.add("manifest", str(exc))
        return None
    path = manifest_path(root)
    missing = [k for k in ("format", "format_version", "config", "config_hash", "shards", "state") if k not in manifest]
    if missing:
        report.add("manifest", f"{path}: missing field(s) {missing}")
        return None
    if manifest["format"] != FORMAT:
        report.add("manifest", f"format is {manifest['format']!r} (expected {FORMAT!r})")
        return None
    if not isinstance(manifest["format_version"], int) or manifest["format_version"] > FORMAT_VERSION:
        report.add(
            "manifest",
            f"format_version {manifest['format_version']!r} (this synthgen reads up to {FORMAT_VERSION}; upgrade it)",
        )
        return None
    if not isinstance(manifest["shards"], dict):
        report.add("manifest", f"shards: expected a mapping of shard path -> record, got {manifest['shards']!r}")
        return None
    state = manifest["state"]
    if state != "complete":
        report.add("manifest", f"state is {state!r}: incomplete: rerun synthgen render to finish")
    return manifest


def _rebuilt_hash(config: SceneConfig, recorded: dict[str, Any]) -> str:
    """pipeline.config_hash of a rebuilt config, without the sections the manifest predates."""
    from synthgen.scene.config import config_hash, recorded_config

    if "exposure" in recorded:
        return config_hash(config)
    data = recorded_config(config)
    del data["exposure"]
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _check_config(manifest: dict[str, Any], report: CheckReport) -> SceneConfig | None:
    from synthgen.dataset.pipeline import plan_shards

    try:
        config = config_from_manifest(manifest["config"])
    except (ValueError, TypeError) as exc:
        report.add("manifest", f"{exc}; only checksum and key_to_shard were checked")
        return None
    raw = hashlib.sha256(json.dumps(manifest["config"], sort_keys=True).encode()).hexdigest()
    if raw != manifest["config_hash"]:
        report.add(
            "manifest",
            f"config_hash {str(manifest['config_hash'])[:12]} is not the hash of the recorded "
            f"config ({raw[:12]}): dataset.json was edited",
        )
    elif _rebuilt_hash(config, manifest["config"]) != raw:
        report.add("manifest", "the recorded config does not rebuild into the same SceneConfig (hash differs)")
    out = config.output
    planned = [shard_relpath(t.split, t.name) for t in plan_shards(out.images, out.shard_size, out.splits)]
    unplanned = sorted(set(manifest["shards"]) - set(planned))
    if unplanned:
        report.add("manifest", f"shards {unplanned} are listed but not planned by the config ({len(planned)} shards)")
    if manifest["state"] == "complete":
        absent = [p for p in planned if p not in manifest["shards"]]
        if absent:
            report.add(
                "manifest",
                f"state is 'complete' but planned shards {absent} are not listed; rerun synthgen render to finish",
            )
    return config


def _shard_samples(path: Path, rel: str, report: CheckReport) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The samples of one shard. A bad sample (a link, an unsafe name, an oversize member: a
    SampleError) is a `decode` failure and left out; any other ShardError (a corrupt or
    truncated tar) ends the shard with a `decode` failure and is raised."""
    from synthgen.dataset.shards import SampleError, ShardError, iter_shard

    def bad_sample(exc: ShardError) -> None:
        if not isinstance(exc, SampleError):
            raise exc
        report.add("decode", f"{exc} (sample not checked)", rel, exc.key)

    samples = iter_shard(path, bad_sample)
    while True:
        try:
            item = next(samples)
        except StopIteration:
            return
        except ShardError as exc:
            report.add("decode", f"{exc} (the samples after this point were not checked)", rel)
            raise
        yield item


def check_dataset(path: str | Path, max_samples: int | None = None, min_in_view: float | None = None) -> CheckReport:
    """Check a dataset folder (see the module docstring for each check).

    Public as `synthgen.qa.check_dataset`. A folder written by `synthgen render` is checked
    against its recorded config; one without a config (`import-bop`, or shards of another
    tool, with or without dataset.json) gets the checks that need only models, poses and
    cameras ("Without a scene config" in the module docstring), the others reported as
    not applicable.

    Args:
        path: the dataset folder (holding dataset.json, or shard-*.tar and models/).
        max_samples: run the per-sample checks (decode, spec, bounds, in_view, mask,
            gt_info) on at most this many samples, in shard order; None checks all.
            manifest, checksum and key_to_shard always cover every shard.
        min_in_view: in_view_fract bound for every instance; None: the config's
            pose.min_in_view, and no in_view check for a dataset without a config.

    Returns:
        A CheckReport; `report.ok` is True when nothing failed.

    Raises:
        ValueError: max_samples < 0, or min_in_view outside [0, 1].
    """
    from synthgen.dataset.shards import ShardError, sha256_file

    if max_samples is not None and max_samples < 0:
        raise ValueError(f"max_samples must be >= 0 or None, got {max_samples}")
    if min_in_view is not None and not 0.0 <= min_in_view <= 1.0:
        raise ValueError(f"min_in_view must be in [0, 1], got {min_in_view}")
    root = Path(path)
    report = CheckReport(str(root), max_samples=max_samples)
    globbed = sorted(root.glob(SHARD_GLOB)) + sorted(root.glob(f"*/{SHARD_GLOB}"))
    has_manifest = manifest_path(root).exists()
    if not has_manifest and globbed:  # a bop-webdataset from elsewhere: its shards, no records
        manifest: dict[str, Any] | None = {"shards": {g.relative_to(root).as_posix(): None for g in globbed}}
        report.skip("manifest", f"no {manifest_path(root).name}: shards found by globbing {SHARD_GLOB}")
        report.skip("checksum", f"no {manifest_path(root).name} records sizes and sha256")
    else:
        manifest = _load_manifest(root, report)
    if manifest is None:
        return report
    config = _check_config(manifest, report) if manifest.get("config") is not None else None
    classes = _Classes(config, report) if config is not None else None
    models = None
    if not has_manifest or manifest.get("config") is None:
        models = _Models(root, report)
        _check_models_eval(root, report)
        for check in ("spec", "bounds"):
            report.skip(check, "no scene config in dataset.json: only models, poses and cameras were checked")
        if min_in_view is None:
            report.skip("in_view", "no scene config and no --min-in-view bound")
    seen = {"mask": 0, "gt_info": 0}

    # locations: key -> [(split, shard index, rel)] where it was found; unknown: split -> indices of
    # shards that are missing or unreadable (their keys cannot be verified); splits: split -> index -> rel
    locations: dict[str, list[tuple[str, int | None, str]]] = {}
    unknown: dict[str, set[int | None]] = {}
    splits: dict[str, dict[int | None, str]] = {}
    for rel, record in sorted(manifest["shards"].items()):
        report.checked_shards += 1
        split, _, name = rel.rpartition("/")
        index = shard_index(name)
        if index is None:
            report.add("key_to_shard", f"shard name {name!r} is not shard-NNNNNN.tar", rel)
        splits.setdefault(split, {})[index] = rel
        shard_path = root / rel
        if ".." in Path(rel).parts or Path(rel).is_absolute():
            report.add("manifest", f"shard path {rel!r} leaves the dataset folder", rel)
            unknown.setdefault(split, set()).add(index)
            continue
        if not shard_path.is_file():
            report.add("checksum", f"{shard_path}: missing (listed in dataset.json); rerun synthgen render", rel)
            unknown.setdefault(split, set()).add(index)
            continue
        unrecorded = record is None and not has_manifest
        if not isinstance(record, dict):
            if not unrecorded:
                report.add("manifest", f"shard record is {type(record).__name__}, expected a mapping", rel)
            record = {}
        size = shard_path.stat().st_size
        if not unrecorded and size != record.get("bytes"):
            report.add("checksum", f"{size} bytes, dataset.json says {record.get('bytes')}", rel)
        digest = "" if unrecorded else sha256_file(shard_path)
        if not unrecorded and digest != record.get("sha256"):
            report.add(
                "checksum",
                f"sha256 {digest[:12]}.. != dataset.json {str(record.get('sha256'))[:12]}..; the shard changed after "
                "it was written (delete it and rerun synthgen render to re-make it)",
                rel,
            )
        keys: list[str] = []
        try:
            for key, members in _shard_samples(shard_path, rel, report):
                keys.append(key)
                locations.setdefault(key, []).append((split, index, rel))
                report.total_samples += 1
                if (config is None and models is None) or (
                    max_samples is not None and report.checked_samples >= max_samples
                ):
                    continue
                report.checked_samples += 1
                try:
                    if config is not None:
                        _check_sample(report, config, classes, rel, key, members, min_in_view)
                    else:
                        _check_foreign_sample(report, models, rel, key, members, min_in_view, seen)
                except (KeyError, TypeError, ValueError, AttributeError) as exc:
                    report.add("decode", f"malformed annotation ({exc!r})", rel, key)
        except ShardError:
            unknown.setdefault(split, set()).add(index)
            continue
        listed = record.get("keys")
        if isinstance(listed, list) and listed != keys:
            extra, absent = sorted(set(keys) - set(listed)), sorted(set(listed) - set(keys))
            why = f"holds keys {extra} that its dataset.json record does not list" if extra else ""
            if absent:
                why += ("; " if why else "") + f"lacks keys {absent} that its dataset.json record lists"
            report.add("key_to_shard", why or "holds its keys in another order than its dataset.json record", rel)
        if not unrecorded and record.get("samples") != len(keys):
            report.add("key_to_shard", f"holds {len(keys)} samples, dataset.json says {record.get('samples')}", rel)

    for key, where in sorted(locations.items()):
        if len(where) > 1:
            for _, _, rel in where:
                others = [r for _, _, r in where if r != rel]
                report.add("key_to_shard", f"key is also in {', '.join(others)} (a key must be in one shard)", rel, key)
    for split, shards in sorted(splits.items()):
        if has_manifest or key_to_shard_path(root, split).exists():
            _check_key_to_shard(root, split, shards, locations, unknown.get(split, set()), report)
    if models is not None and report.checked_samples:
        for check, member in (("mask", "mask.json / mask_visib.json"), ("gt_info", "gt_info.json")):
            if not seen[check]:
                report.skip(check, f"no checked sample has {member}")

    if not has_manifest:
        return report
    listed = {Path(rel).as_posix() for rel in manifest["shards"]}
    for stray in sorted(root.rglob("shard-*.tar")):
        rel = stray.relative_to(root).as_posix()
        if rel not in listed:
            report.add("manifest", f"{stray}: on disk but not listed in dataset.json (a foreign or stale shard?)", rel)
    return report


def _check_key_to_shard(
    root: Path, split: str, shards: dict[int | None, str], locations, unreadable: set, report: CheckReport
) -> None:
    """DIR[/split]/key_to_shard.json against the keys actually found in the split's shards."""
    path = key_to_shard_path(root, split)
    try:
        mapping = read_key_to_shard(root, split)
    except FileNotFoundError:
        report.add("key_to_shard", f"{path}: missing")
        return
    except (ValueError, UnicodeDecodeError, OSError) as exc:
        report.add("key_to_shard", f"{path}: not valid JSON ({exc})")
        return
    if not isinstance(mapping, dict):
        report.add("key_to_shard", f"{path}: expected a JSON object key -> shard index, got {type(mapping).__name__}")
        return
    found: dict[str, list[tuple[int | None, str]]] = {}
    for key, where in locations.items():
        for s, index, rel in where:
            if s == split:
                found.setdefault(key, []).append((index, rel))
    label = path.relative_to(root).as_posix()
    for key, places in sorted(found.items()):
        for index, rel in places:
            if key not in mapping:
                report.add("key_to_shard", f"in the shard but missing from {label}", rel, key)
            elif mapping[key] != index and len(places) == 1:
                report.add(
                    "key_to_shard", f"{label} maps it to shard {mapping[key]!r}, it is in shard {index}", rel, key
                )
    for key, index in sorted(mapping.items()):
        if key in found:
            continue
        if index in unreadable:
            continue  # that shard is missing or unreadable: already reported
        rel = shards.get(index) if isinstance(index, int) else None
        if rel is None:
            report.add("key_to_shard", f"{label} maps it to shard {index!r}, which dataset.json does not list", key=key)
        else:
            report.add("key_to_shard", f"{label} maps it to this shard, but the shard does not hold it", rel, key)
