"""The checks of one sample of a dataset without a scene config (`synthgen import-bop`, or
shards another tool wrote): `decode`, then for each instance `mask`, `gt_info` and `in_view`
against the dataset's own models, to another renderer's tolerance (checks.foreign_tolerance).

See synthgen.inspect.qa's module docstring ("Without a scene config") for what each tests.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np

from synthgen.inspect.checks.foreign_models import ForeignModels
from synthgen.inspect.checks.foreign_tolerance import (
    FOREIGN_BBOX_TOL_PX,
    FOREIGN_COUNT_EDGE_FRACTION,
    FOREIGN_COUNT_REL_TOL,
    FOREIGN_MASK_MIN_IOU,
    bop_box,
    boxes_near,
    count_tolerance,
    edge_band,
)
from synthgen.inspect.checks.pixels import NO_BOX, iou
from synthgen.inspect.checks.report import CheckReport

if TYPE_CHECKING:
    from synthgen.dataset.shards import DecodedSample

__all__ = ["ForeignSampleChecks"]

_MASK_MEMBERS = (("mask", "mask.json / mask_visib.json"), ("gt_info", "gt_info.json"))


class ForeignSampleChecks:
    """The checks that need only the models, the poses and the cameras (no scene config).

    Args:
        models: the dataset's own models.
        report: where failures go.
        min_in_view: in_view_fract bound of every instance; None: no in_view check.
    """

    def __init__(self, models: ForeignModels, report: CheckReport, min_in_view: float | None):
        self.models, self.report, self.min_in_view = models, report, min_in_view
        self.seen = {"mask": 0, "gt_info": 0}  # samples that had masks, gt_info

    def check(self, rel: str, key: str, members: dict[str, bytes]) -> None:
        """Check one sample: decode and its camera, then each instance.

        Args:
            rel: the shard's path relative to the dataset folder.
            key: the sample key.
            members: member name (KEY.EXT) -> bytes, as the shard holds them.
        """
        sample = _decode(self.report, self.models, rel, key, members)
        if sample is None:
            return
        if sample.masks is not None or sample.masks_visib is not None:
            self.seen["mask"] += 1
        if sample.gt_info is not None:
            self.seen["gt_info"] += 1
        for i, (obj_id, (R, t)) in enumerate(zip(sample.obj_ids, sample.poses, strict=True)):
            self._check_instance(rel, key, sample, i, obj_id, R, t)

    def finish(self) -> None:
        """Mark mask and gt_info not applicable when no checked sample had those members."""
        if not self.report.checked_samples:
            return
        for check, member in _MASK_MEMBERS:
            if not self.seen[check]:
                self.report.skip(check, f"no checked sample has {member}")

    def _check_instance(
        self, rel: str, key: str, sample: DecodedSample, i: int, obj_id: int, R: np.ndarray, t: np.ndarray
    ) -> None:
        """The pose, then masks and gt_info against each other and against the model's silhouette."""
        from synthgen.core.silhouette import silhouette
        from synthgen.dataset.shards import pose_problem

        problem = pose_problem(R, t)  # decode_sample refused these already; kept for callers of other decoders
        if problem:
            self.report.add("decode", problem, rel, key, i)
            return
        where = (rel, key, i)
        masks, visibs, infos = sample.masks, sample.masks_visib, sample.gt_info
        info = infos[i] if infos is not None else None
        stored = masks[i] if masks is not None else None
        visib = visibs[i] if visibs is not None else None
        if visib is not None and stored is not None:
            outside = int((visib & ~stored).sum())
            if outside:
                self.report.add("mask", f"mask_visib.json has {outside} pixels outside mask.json", *where)
        if info is not None:
            _check_counts(self.report, where, info, visib, stored, sample.depth)
        mesh = self.models.get(obj_id, rel, key, i)
        if mesh is None:
            return
        height, width = sample.image.shape[:2]
        try:
            sil = silhouette(mesh[0], mesh[1], R, t, sample.K, (width, height))
        except ValueError as exc:
            self.report.add("mask", f"no silhouette under the stored pose: {exc}", *where)
            return
        if self.min_in_view is not None:
            _check_in_view(self.report, where, sil, self.min_in_view)
        if stored is not None:
            _check_mask(self.report, where, sil, stored)
        if info is not None and isinstance(info, dict):
            problems = _silhouette_gt_info_problems(sil, info, visib)
            if problems:
                self.report.add("gt_info", "; ".join(problems), *where)


def _decode(
    report: CheckReport, models: ForeignModels, rel: str, key: str, members: dict[str, bytes]
) -> DecodedSample | None:
    """`decode`: the decoded sample, its image the size its camera states, a finite cam_K and a
    camera pose (if any) that is one; None when it does not decode or cam_K is not finite."""
    from synthgen.dataset.shards import ShardError, decode_sample

    try:
        sample = decode_sample(members, source=f"{rel}:{key}", key=key)
    except ShardError as exc:
        report.add("decode", str(exc), rel, key, getattr(exc, "instance", None))
        return None
    height, width = sample.image.shape[:2]
    camera = json.loads(members["camera.json"])
    stated, where = (camera.get("width"), camera.get("height")), "camera.json"
    if not all(isinstance(v, int) for v in stated):
        stated, where = models.image_size, "DIR/camera.json"
    if stated is not None and all(isinstance(v, int) for v in stated) and tuple(stated) != (width, height):
        report.add("decode", f"image is {width}x{height}, {where} states {stated[0]}x{stated[1]}", rel, key)
    K = sample.K
    if not np.all(np.isfinite(K)):
        report.add("decode", f"camera.json cam_K {K.reshape(-1).tolist()} has non-finite values", rel, key)
        return None
    _check_camera_pose(report, rel, key, camera)
    return sample


def _check_camera_pose(report: CheckReport, rel: str, key: str, camera: dict) -> None:
    """`decode`: BOP's cam_R_w2c / cam_t_w2c (the camera's pose in the world of a real scene),
    when given, are both there and a rotation and translation."""
    from synthgen.dataset.shards import pose_problem

    if "cam_R_w2c" not in camera and "cam_t_w2c" not in camera:
        return
    names = ("cam_R_w2c", "cam_t_w2c")
    try:
        R_w, t_w = (np.asarray(camera[n], dtype=np.float64) for n in names)
        problem = pose_problem(R_w.reshape(3, 3), t_w.reshape(3), names=names)
    except (KeyError, TypeError, ValueError) as exc:
        problem = f"cam_R_w2c / cam_t_w2c: {exc!r} (expected both: 9 numbers, 3x3 row-major, and 3, mm)"
    if problem:
        report.add("decode", f"camera.json: {problem}", rel, key)


def _check_counts(
    report: CheckReport,
    where: tuple,
    info: Any,
    visib: np.ndarray | None,
    mask: np.ndarray | None,
    depth: np.ndarray | None,
) -> None:
    """`gt_info`: its own counts agree with each other (exactly) and with the stored masks and depth
    (to the edge tolerance: BOP's calc_gt_info and calc_gt_masks render the model in separate runs)."""
    if not isinstance(info, dict):
        report.add("gt_info", f"expected a JSON object, got {type(info).__name__}", *where)
        return
    problems = []
    px_all, px_visib, fract = info.get("px_count_all"), info.get("px_count_visib"), info.get("visib_fract")
    if visib is not None and isinstance(px_visib, int | float):
        have, tol = int(visib.sum()), count_tolerance(visib, border_is_edge=False)
        if abs(px_visib - have) > tol:
            problems.append(f"px_count_visib {px_visib} (mask_visib.json has {have} pixels, tolerance {tol:.0f})")
    valid = info.get("px_count_valid")
    if mask is not None and depth is not None and valid is not None:
        have, tol = int((mask & (depth > 0)).sum()), count_tolerance(mask, border_is_edge=False)
        if not isinstance(valid, int | float) or abs(valid - have) > tol:
            problems.append(f"px_count_valid {valid} (mask.json pixels with depth > 0: {have}, tolerance {tol:.0f})")
    if isinstance(px_all, int | float) and isinstance(px_visib, int | float) and isinstance(fract, int | float):
        want = px_visib / px_all if px_all else 0.0
        if abs(fract - want) > 1e-6:
            problems.append(f"visib_fract {fract} (px_count_visib / px_count_all = {want:.6f})")
    else:
        problems.append(f"px_count_all {px_all!r}, px_count_visib {px_visib!r}, visib_fract {fract!r}: need numbers")
    if problems:
        report.add("gt_info", "; ".join(problems), *where)


def _check_in_view(report: CheckReport, where: tuple, sil, min_in_view: float) -> None:
    """`in_view`: in_view_fract >= --min-in-view."""
    if sil.in_view_fract < min_in_view - 1e-12:
        report.add(
            "in_view",
            f"in_view_fract {sil.in_view_fract:.4f} < --min-in-view {min_in_view} "
            f"({sil.px_count_in_image} of {sil.px_count_all} silhouette pixels inside the image)",
            *where,
        )


def _check_mask(report: CheckReport, where: tuple, sil, stored: np.ndarray) -> None:
    """`mask`: every pixel where mask.json and our silhouette differ is in the 1-px band about its
    edge, and IoU >= FOREIGN_MASK_MIN_IOU unless no more pixels differ than one edge layer."""
    ours = sil.image_mask()
    overlap = iou(stored, ours)
    band = edge_band(ours, border_is_edge=False)
    off_edge = int(((stored ^ ours) & ~band).sum())
    differing = int((stored ^ ours).sum())
    layer = int((band & ours).sum())  # one layer of edge pixels
    if (overlap < FOREIGN_MASK_MIN_IOU and differing > layer) or off_edge:
        report.add(
            "mask",
            f"mask.json differs from the projected model: IoU {overlap:.4f} with {differing} differing pixels "
            f"(need IoU >= {FOREIGN_MASK_MIN_IOU} or at most the {layer} edge pixels), {off_edge} differing "
            f"pixels more than 1 px from the silhouette's edge (need 0); {int(stored.sum())} stored vs "
            f"{int(ours.sum())} projected pixels",
            *where,
        )


def _silhouette_gt_info_problems(sil, info: dict, visib: np.ndarray | None) -> list[str]:
    """`gt_info` against our silhouette: px_count_all and bbox_obj, bbox_visib against mask_visib,
    to the tolerances; [-1, -1, -1, -1] boxes when px_count_visib is 0."""
    from synthgen.core.silhouette import mask_bbox

    problems = []
    tol = count_tolerance(sil.mask, border_is_edge=True)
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
        return problems
    want = bop_box(sil.bbox())
    if not boxes_near(box, want, FOREIGN_BBOX_TOL_PX, FOREIGN_BBOX_TOL_PX):
        problems.append(f"bbox_obj {box} (recomputed: {want}, BOP's w = x_max - x_min, to {FOREIGN_BBOX_TOL_PX} px)")
    if visib is not None and isinstance(info.get("bbox_visib"), list):
        want_v = bop_box(mask_bbox(visib))
        if not boxes_near(info["bbox_visib"], want_v, 1, 2):
            problems.append(
                f"bbox_visib {info['bbox_visib']} (from mask_visib.json: {want_v}, BOP's w = x_max - "
                "x_min; x, y to 1 px, w, h to 2)"
            )
    return problems
