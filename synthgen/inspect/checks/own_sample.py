"""The checks of one sample of a dataset `synthgen render` wrote, against its recorded
config: `decode`, `spec`, then for each instance `bounds`, `in_view`, `mask` and `gt_info`.

See synthgen.inspect.qa's module docstring for what each check tests.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from synthgen.inspect.checks.own_classes import ConfigClasses, check_translation_bounds
from synthgen.inspect.checks.pixels import NO_BOX, iou
from synthgen.inspect.checks.report import CheckReport
from synthgen.scene.config import SceneConfig

if TYPE_CHECKING:
    from synthgen.dataset.shards import DecodedSample

__all__ = ["MASK_MIN_IOU", "OwnSampleChecks"]

MASK_MIN_IOU = 0.99
_SPEC_TOL = 1e-9


class OwnSampleChecks:
    """The per-sample checks of a dataset with a scene config (one written by `synthgen render`).

    Args:
        config: the recorded config, rebuilt (checks.manifest.check_recorded_config).
        classes: its classes' geometry and bounds.
        report: where failures go.
        min_in_view: in_view_fract bound of every instance; None: the config's pose.min_in_view.
    """

    def __init__(
        self, config: SceneConfig, classes: ConfigClasses, report: CheckReport, min_in_view: float | None = None
    ):
        self.config, self.classes, self.report, self.min_in_view = config, classes, report, min_in_view

    def check(self, rel: str, key: str, members: dict[str, bytes]) -> None:
        """Check one sample: decode and spec, then each instance of a known class.

        Args:
            rel: the shard's path relative to the dataset folder.
            key: the sample key.
            members: member name (KEY.EXT) -> bytes, as the shard holds them.
        """
        sample = _decode(self.report, self.config, rel, key, members)
        if sample is None:
            return
        class_names = _class_names(self.report, self.classes, rel, key, sample)
        K0, aug = _check_recorded_spec(self.report, rel, key, sample, class_names)
        if not self.classes.usable:
            return
        for i, name in enumerate(class_names):
            if name is not None:
                self._check_instance(rel, key, sample, i, name, K0, aug)

    def finish(self) -> None:
        """Nothing is concluded from the samples together."""

    def _check_instance(
        self, rel: str, key: str, sample: DecodedSample, i: int, name: str, K0: np.ndarray | None, aug: dict
    ) -> None:
        """bounds, then in_view, mask and gt_info against the class's silhouette under the stored pose."""
        from synthgen.core.silhouette import silhouette

        R, t = sample.poses[i]
        if K0 is not None and not aug.get("flip"):
            _check_bounds(self.report, self.classes, rel, key, i, name, t, K0, aug)
        geom = self.classes.geometry(name)
        if geom is None or not _is_rotation(R):
            return
        height, width = sample.image.shape[:2]
        try:
            sil = silhouette(geom.vertices, geom.faces, R, t, sample.K, (width, height), geom.closed)
        except ValueError as exc:
            self.report.add("in_view", f"no silhouette under the stored pose: {exc}", rel, key, i)
            return
        where = (rel, key, i)
        _check_in_view(self.report, where, sil, self.config.pose.min_in_view, self.min_in_view)
        stored, visib = sample.masks[i], sample.masks_visib[i]
        _check_masks(self.report, where, sil, stored, visib)
        expected = _expected_gt_info(sil, stored, visib, sample.depth)
        problems = _gt_info_mismatches(sample.gt_info[i], expected)  # `gt_info`
        if problems:
            self.report.add("gt_info", "; ".join(problems), *where)


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6)


def _decode(
    report: CheckReport, config: SceneConfig, rel: str, key: str, members: dict[str, bytes]
) -> DecodedSample | None:
    """`decode`: the decoded sample, or None when it does not decode or its image is not the
    config's camera size; also the image format and depth the config's output asks for."""
    from synthgen.dataset.shards import ShardError, decode_sample

    try:
        sample = decode_sample(members, source=f"{rel}:{key}", key=key)
    except ShardError as exc:
        report.add("decode", str(exc), rel, key, getattr(exc, "instance", None))
        return None
    cam = config.camera
    height, width = sample.image.shape[:2]
    if (width, height) != (cam.width, cam.height):
        report.add("decode", f"image is {width}x{height}, the config's camera is {cam.width}x{cam.height}", rel, key)
        return None
    rgb = f"rgb.{config.output.image_format}"
    if rgb not in members:
        report.add("decode", f"no {rgb} (output.image_format is {config.output.image_format!r})", rel, key)
    if config.output.depth and sample.depth is None:
        report.add("decode", "no depth.png although output.depth is true", rel, key)
    return sample


def _class_names(
    report: CheckReport, classes: ConfigClasses, rel: str, key: str, sample: DecodedSample
) -> list[str | None]:
    """`decode`: every R is a rotation and every obj_id a class of the config; the class name of
    each instance (None where unknown, or where the registry did not load)."""
    class_names: list[str | None] = [None] * len(sample.poses)
    for i, (obj_id, (R, _)) in enumerate(zip(sample.obj_ids, sample.poses, strict=True)):
        if not _is_rotation(R):
            report.add("decode", f"cam_R_m2c {np.round(R.reshape(-1), 6).tolist()} is not a rotation", rel, key, i)
        if classes.usable:
            if obj_id not in classes.by_id:
                report.add(
                    "decode", f"obj_id {obj_id} is not a class of this dataset (ids {classes.by_id})", rel, key, i
                )
            else:
                class_names[i] = classes.by_id[obj_id]
    return class_names


def _check_recorded_spec(
    report: CheckReport, rel: str, key: str, sample: DecodedSample, class_names: list[str | None]
) -> tuple[np.ndarray | None, dict]:
    """`spec` from KEY.synthgen.json; returns (pre-augmentation K (3, 3), augmentation dict),
    K None when there is no readable spec (then bounds cannot be checked)."""
    ours = sample.synthgen
    if ours is None:
        report.add("spec", "no synthgen.json: the augmentation cannot be undone, bounds not checked", rel, key)
        return None, {}
    aug: dict = {}
    try:
        K0, aug, spec_objects = _spec_camera_and_augmentation(ours)
        _check_spec(report, rel, key, sample, K0, aug, spec_objects, class_names)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        report.add("spec", f"synthgen.json: malformed spec ({exc!r}); bounds not checked", rel, key)
        return None, aug
    return K0, aug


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
    if len(spec_objects) != len(sample.poses):
        report.add("spec", f"synthgen.json spec has {len(spec_objects)} objects, gt.json {len(sample.poses)}", rel, key)
        return
    drawn = [(np.asarray(o["R"], float).reshape(3, 3), np.asarray(o["t"], float).reshape(3)) for o in spec_objects]
    K_expected, poses = augmented_camera_and_poses(K0, drawn, augment)
    if not np.allclose(K_expected, sample.K, rtol=0, atol=_SPEC_TOL):
        report.add(
            "spec",
            f"camera.json cam_K {np.round(sample.K.reshape(-1), 6).tolist()} is not spec.camera.K shifted by "
            f"shift_px {list(shift)}: {np.round(K_expected.reshape(-1), 6).tolist()}",
            rel,
            key,
        )
    for i, ((R_exp, t_exp), (R, t), o) in enumerate(zip(poses, sample.poses, spec_objects, strict=True)):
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


def _check_bounds(report, classes: ConfigClasses, rel, key, i, name, t, K0, aug) -> None:
    """`bounds`: the translation lies in the class's Eq. 3.12 bounds (check_translation_bounds)."""
    bounds, why = classes.bounds(name)
    if bounds is None:
        report.add("bounds", f"the recorded config gives no bounds for {name!r}: {why}", rel, key, i)
        return
    problem = check_translation_bounds(bounds, t, K0, float(aug.get("rotate_deg", 0.0)))
    if problem:
        report.add("bounds", problem, rel, key, i)


def _check_in_view(report: CheckReport, where: tuple, sil, config_bound: float, min_in_view: float | None) -> None:
    """`in_view`: in_view_fract >= pose.min_in_view (or --min-in-view when given)."""
    bound = config_bound if min_in_view is None else min_in_view
    if sil.in_view_fract < bound - 1e-12:
        which = "pose.min_in_view" if min_in_view is None else "--min-in-view"
        report.add(
            "in_view",
            f"in_view_fract {sil.in_view_fract:.4f} < {which} {bound} "
            f"({sil.px_count_in_image} of {sil.px_count_all} silhouette pixels inside the image)",
            *where,
        )


def _check_masks(report: CheckReport, where: tuple, sil, stored: np.ndarray, visib: np.ndarray) -> None:
    """`mask`: the full mask matches the projected mesh; the visible mask lies inside it."""
    full = sil.image_mask()
    overlap = iou(stored, full)
    if overlap < MASK_MIN_IOU:
        report.add(
            "mask",
            f"mask.json differs from the projected mesh: IoU {overlap:.4f} < {MASK_MIN_IOU} "
            f"({int(stored.sum())} stored vs {int(full.sum())} projected pixels)",
            *where,
        )
    outside = int((visib & ~stored).sum())
    if outside:
        report.add("mask", f"mask_visib.json has {outside} pixels outside mask.json", *where)


def _expected_gt_info(sil, stored: np.ndarray, visib: np.ndarray, depth: np.ndarray | None) -> dict[str, Any]:
    """BOP's gt_info of an instance recomputed from its masks, the depth and our silhouette."""
    from synthgen.core.silhouette import mask_bbox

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
    return expected


def _gt_info_mismatches(stored: Any, expected: dict[str, Any]) -> list[str]:
    """What differs between a stored gt_info and the recomputed one, one phrase per field."""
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
        else:
            ok = have == want
        if not ok:
            out.append(f"{name} {have} (recomputed: {want})")
    return out
