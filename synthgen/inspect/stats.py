"""Dataset statistics: what poses, visibilities and classes a rendered dataset holds.

`dataset_stats` reads the JSON members of every sample (camera, gt, gt_info, synthgen)
and, for the brightness panels, the image and the visible masks (`brightness=False`
skips them: then only JSON is read, quick on large datasets); `write_stats` draws the
numbers as one PNG of labelled histogram panels with PIL (no plotting library):

    depth t_z (m)                  with the scene's pose.z range, when it was given
    lateral offset t_x, t_y (m)    two overlaid series
    projected centre to principal point (px)
    viewing direction in the object frame: d = -R^T t / |t| (the camera as seen from the
        object), azimuth atan2(d_y, d_x) against elevation asin(d_z) on equal-area bins, so
        uniform SO(3) rotations give a flat map and gaps in coverage show as empty cells
    rotation angle of R, with the uniform-SO(3) density (1 - cos a) / pi overlaid
    visib_fract (BOP), in_view_fract (ours, with the scene's min_in_view)
    objects per image, instances per class
    object brightness: per instance, the median max(r, g, b) of the stored image within the
        visible mask, and the share of those pixels at >= 250 (clipped); with the median of
        the one and the 90th percentile of the other (synthgen.finish.exposure.object_brightness,
        the measure of docs/exposure.md)

The panel drawers (`histogram_panel`, `bar_panel`, `heatmap_panel`) are reusable: each
returns a PIL image of the requested size with title, axis ticks and counts.
"""

from __future__ import annotations

import io
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import write_image_atomic, write_json_atomic
from synthgen.core.fonts import load_font
from synthgen.core.geometry import project_points
from synthgen.dataset import bop_io
from synthgen.dataset.manifest import dataset_shards, instance_class_names, load_manifest
from synthgen.finish.exposure import CLIP_LEVEL, object_brightness

__all__ = [
    "bar_panel",
    "brightness_summary",
    "dataset_stats",
    "heatmap_panel",
    "histogram_panel",
    "nice_ticks",
    "rotation_angle_density",
    "stats_summary",
    "write_stats",
]

PANEL_SIZE = (440, 300)
COLUMNS = 3
HEADER_HEIGHT = 34
_BAR = (66, 120, 200)
_BAR_2 = (230, 120, 30)
_CURVE = (200, 30, 30)
_GUIDE = (120, 120, 120)
_AXIS = (40, 40, 40)
_GRID = (228, 228, 228)


# ----------------------------------------------------------------------------- numbers


def rotation_angle_density(angle_rad: np.ndarray) -> np.ndarray:
    """Density of the rotation angle a in [0, pi] of a uniform (Haar) rotation: (1 - cos a) / pi."""
    return (1.0 - np.cos(angle_rad)) / math.pi


def _json_member(members: dict[str, bytes], member: str, where: str, required: bool = True) -> Any:
    """One JSON member of a sample; errors name the sample and the member."""
    from synthgen.dataset.shards import ShardError

    if member not in members:
        if required:
            raise ShardError(f"{where}: {member}: missing member (the shard is incomplete or not bop-webdataset)")
        return None
    try:
        return json.loads(members[member])
    except (ValueError, RecursionError) as exc:
        raise ShardError(f"{where}: {member}: not valid JSON ({exc})") from exc


def brightness_summary(median: np.ndarray, clipped: np.ndarray) -> dict[str, float | int]:
    """The exposure figures of per-instance brightness: what docs/exposure.md targets.

    Args:
        median: (N,) per-instance median max-channel value (0-255), NaN for no mask.
        clipped: (N,) per-instance share of clipped pixels (0-1), NaN for no mask.

    Returns:
        {"brightness_median": median of `median`, "clipped_share_p90": 90th percentile of
        `clipped` (numpy's linear interpolation), "instances_measured": instances with a
        visible pixel}; NaN figures when none was measured.
    """
    median, clipped = np.asarray(median, dtype=np.float64), np.asarray(clipped, dtype=np.float64)
    ok = np.isfinite(median) & np.isfinite(clipped)
    if not ok.any():
        return {"brightness_median": math.nan, "clipped_share_p90": math.nan, "instances_measured": 0}
    return {
        "brightness_median": float(np.median(median[ok])),
        "clipped_share_p90": float(np.percentile(clipped[ok], 90)),
        "instances_measured": int(ok.sum()),
    }


def _instance_brightness(members: dict[str, bytes], n: int, where: str) -> tuple[list[float], list[float]]:
    """(median, clipped share) per instance of one sample; NaN without an image or masks."""
    from PIL import Image

    from synthgen.dataset.shards import IMAGE_MEMBERS, ShardError

    rgb = next((members[m] for m in (*IMAGE_MEMBERS, "rgb.jpeg") if m in members), None)
    raw = _json_member(members, "mask_visib.json", where, required=False)
    if rgb is None or raw is None:
        return [math.nan] * n, [math.nan] * n
    try:
        with Image.open(io.BytesIO(rgb)) as im:
            image = np.asarray(im.convert("RGB"), dtype=np.uint8)
        rles = bop_io.rles_from_bop(raw)
        for r in rles:  # before decoding: a hostile size would allocate H * W first
            size = r.get("size") if isinstance(r, dict) else None
            if size != list(image.shape[:2]):
                raise ValueError(f"RLE size {size!r}, the image is {list(image.shape[:2])}")
        masks = [bop_io.rle_to_mask(r) for r in rles]
    except (OSError, ValueError, TypeError, OverflowError) as exc:
        raise ShardError(f"{where}: rgb or mask_visib.json: {exc}") from exc
    if len(masks) != n or any(m.shape != image.shape[:2] for m in masks):
        raise ShardError(f"{where}: mask_visib.json: {len(masks)} masks for {n} instances of a {image.shape} image")
    pairs = [object_brightness(image, m) for m in masks]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _sample_numbers(members: dict[str, bytes], where: str, key: str, brightness: bool) -> dict[str, Any]:
    """One sample's rows for `dataset_stats` (lists per instance, and K and the projected origins).

    Raises:
        SampleError: naming the sample, member and field: a missing or malformed member, a
            NaN or non-rotation pose, instance counts that disagree. Never KeyError or TypeError.
    """
    from synthgen.dataset.shards import SampleError, ShardError, pose_problem

    def load(member: str, expected: type, required: bool = True) -> Any:
        try:
            value = _json_member(members, member, where, required)
        except ShardError as exc:
            raise SampleError(str(exc), where, key, member) from exc
        if value is not None and not isinstance(value, expected):
            raise SampleError(f"{where}: {member}: expected a JSON {expected.__name__}, got {type(value).__name__}",
                              where, key, member)  # fmt: skip
        return value

    member, instance = "camera.json", None
    try:
        K, _ = bop_io.camera_from_bop(load("camera.json", dict))
        gt, gt_info, ours = load("gt.json", list), load("gt_info.json", list), load("synthgen.json", dict, False)
        if len(gt_info) != len(gt):
            raise ValueError(f"gt_info.json has {len(gt_info)} instances, gt.json {len(gt)}")
        member = "gt.json"
        ids, Rs, ts = [], [], []
        for i, g in enumerate(gt):
            instance = i  # the except below names it
            R, t = bop_io.pose_from_bop(g["cam_R_m2c"], g["cam_t_m2c"])
            problem = pose_problem(R, t)
            if problem:
                raise ValueError(problem)
            ids.append(int(g["obj_id"]))
            Rs.append(R)
            ts.append(t)
        member, instance = "gt_info.json", None
        visib = []
        for i, info in enumerate(gt_info):
            instance = i
            visib.append(float(info.get("visib_fract", math.nan)))
        member, instance = "synthgen.json", None
        fractions = (ours or {}).get("in_view_fract")
        if not isinstance(fractions, list) or len(fractions) != len(gt):
            fractions = [math.nan] * len(gt)
        in_view = [float(f) for f in fractions]
        names = instance_class_names(ids, ours)
    except SampleError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as exc:
        why = f"no {exc.args[0]!r}" if isinstance(exc, KeyError) and exc.args else str(exc)
        at = f"instance {instance}: " if instance is not None else ""
        raise SampleError(f"{where}: {member}: {at}{why}", where, key, member, instance) from exc
    with np.errstate(divide="ignore", invalid="ignore"):  # an origin at z = 0 has no projection
        uv = project_points(np.array(ts, dtype=np.float64).reshape(-1, 3), K)  # model origins
    if brightness:
        try:
            bright, clipped = _instance_brightness(members, len(gt), where)
        except ShardError as exc:
            raise SampleError(str(exc), where, key, "mask_visib.json") from exc
    else:
        bright, clipped = [math.nan] * len(gt), [math.nan] * len(gt)
    return {"K": K, "R": Rs, "t": ts, "uv": uv, "ids": ids, "names": names, "visib": visib,
            "in_view": in_view, "bright": bright, "clipped": clipped}  # fmt: skip


def dataset_stats(
    dataset_dir: str | Path, split: str | None = None, brightness: bool = True, on_error: str = "raise"
) -> dict[str, Any]:
    """The per-instance and per-image numbers of a dataset (all splits, or one).

    Args:
        dataset_dir: the dataset folder.
        split: one split, or None for all.
        brightness: decode every image and visible mask for the object brightness
            figures (else they are NaN and only JSON members are read).
        on_error: a bad sample or corrupt shard: "raise", or "skip" (left out and counted
            in "skipped").

    Returns:
        A dict; per-instance arrays are (N,) float64 in instance order (shard order, then
        gt.json order), N = "instances":
            "images": int, "instances": int, "keys": [str] per image,
            "objects_per_image": (images,) int array,
            "class_names": [str] per instance, "obj_ids": (N,) int,
            "class_counts": {class name: count}, the manifest's classes in its order (zeros
                kept), then any other class by obj_id,
            "t_x", "t_y", "t_z": metres, camera frame,
            "centre_offset_px": distance of the projected model origin K t from (cx, cy),
            "view_azimuth_deg" in (-180, 180], "view_elevation_deg" in [-90, 90]: of
                d = -R^T t / |t|, the direction from the object to the camera in the object frame,
            "rotation_angle_deg": angle of R in [0, 180],
            "visib_fract": gt_info (BOP), "in_view_fract": from synthgen.json (NaN where absent),
            "z_range": the config's pose.z [min, max] in metres, or None,
            "min_in_view": the config's pose.min_in_view, or None,
            "count_range": the config's objects.count [min, max] instances per image, or None,
            "brightness_median_px": per instance, the median max(r, g, b) (0-255) of the stored
                image within the visible mask; "clipped_share": the share of those pixels
                at >= 250 (synthgen.finish.exposure.object_brightness; NaN without a mask),
            "brightness": brightness_summary of the two (the median brightness and the
                90th percentile of the clipped share),
            "exposure": the config's exposure section as recorded, or None (rendered before
                the exposure model, or not by synthgen),
            "skipped": the SkippedSamples of on_error "skip" (falsy when none was).

    Raises:
        FileNotFoundError, ValueError: see synthgen.dataset.manifest.dataset_shards.
        synthgen.dataset.shards.ShardError: under on_error "raise", a corrupt shard, or
            (SampleError) a sample with a missing or malformed member, naming shard, key
            and member.
    """
    from synthgen.dataset.shards import SampleError, SkippedSamples, iter_shard

    skipped = SkippedSamples(on_error)

    shards = dataset_shards(dataset_dir, split)
    keys, per_image = [], []
    names: list[str] = []
    obj_ids: list[int] = []
    t_all, R_all, K_all, uv_all, visib, in_view = [], [], [], [], [], []
    bright, clipped = [], []
    for entry in shards:
        for key, members in iter_shard(entry.path, skipped.handle):
            try:
                row = _sample_numbers(members, f"{entry.path}:{key}", key, brightness)
            except SampleError as exc:
                skipped.handle(exc)
                continue
            R_all += row["R"]
            t_all += row["t"]
            K_all += [row["K"]] * len(row["t"])
            uv_all.append(row["uv"])
            visib += row["visib"]
            in_view += row["in_view"]
            bright += row["bright"]
            clipped += row["clipped"]
            names += row["names"]
            obj_ids += row["ids"]
            keys.append(key)
            per_image.append(len(row["t"]))

    n = len(t_all)
    t = np.array(t_all, dtype=np.float64).reshape(n, 3)
    R = np.array(R_all, dtype=np.float64).reshape(n, 3, 3)
    K = np.array(K_all, dtype=np.float64).reshape(n, 3, 3)
    uv = np.concatenate(uv_all).reshape(n, 2) if uv_all else np.zeros((0, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        view = -np.einsum("nji,nj->ni", R, t) / np.linalg.norm(t, axis=1, keepdims=True)
    cos_angle = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)

    manifest = load_manifest(dataset_dir)
    class_counts = {str(c): 0 for c in manifest.get("classes", [])}
    first_id = {}
    for name, obj_id in zip(names, obj_ids, strict=True):
        first_id.setdefault(name, obj_id)
    for name in sorted(first_id, key=first_id.get):  # classes the manifest does not list: by obj_id
        class_counts.setdefault(name, 0)
    for name in names:
        class_counts[name] += 1
    config = manifest.get("config") or {}  # None for a dataset imported from BOP
    pose = config.get("pose", {}) or {}
    z_range = pose.get("z")
    count = (config.get("objects") or {}).get("count")
    bright_a, clipped_a = np.array(bright, dtype=np.float64), np.array(clipped, dtype=np.float64)
    exposure = config.get("exposure")
    return {
        "images": len(keys),
        "instances": n,
        "keys": keys,
        "objects_per_image": np.array(per_image, dtype=np.int64),
        "class_names": names,
        "obj_ids": np.array(obj_ids, dtype=np.int64),
        "class_counts": class_counts,
        "t_x": t[:, 0],
        "t_y": t[:, 1],
        "t_z": t[:, 2],
        "centre_offset_px": np.hypot(uv[:, 0] - K[:, 0, 2], uv[:, 1] - K[:, 1, 2]),
        "view_azimuth_deg": np.degrees(np.arctan2(view[:, 1], view[:, 0])),
        "view_elevation_deg": np.degrees(np.arcsin(np.clip(view[:, 2], -1.0, 1.0))),
        "rotation_angle_deg": np.degrees(np.arccos(cos_angle)),
        "visib_fract": np.array(visib, dtype=np.float64),
        "in_view_fract": np.array(in_view, dtype=np.float64),
        "z_range": [float(z) for z in z_range] if isinstance(z_range, list | tuple) and len(z_range) == 2 else None,
        "min_in_view": float(pose["min_in_view"]) if isinstance(pose.get("min_in_view"), int | float) else None,
        "count_range": [int(c) for c in count] if isinstance(count, list | tuple) and len(count) == 2 else None,
        "brightness_median_px": bright_a,
        "clipped_share": clipped_a,
        "brightness": brightness_summary(bright_a, clipped_a),
        "exposure": exposure if isinstance(exposure, dict) else None,
        "skipped": skipped,
    }


# ----------------------------------------------------------------------------- panel drawing


def nice_ticks(lo: float, hi: float, max_ticks: int = 6, integer: bool = False) -> list[float]:
    """Round tick values (1, 2, 2.5, 5 x 10^k steps) covering [lo, hi], at most about max_ticks."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo] if math.isfinite(lo) else []
    raw = (hi - lo) / max(1, max_ticks - 1)
    base = 10 ** math.floor(math.log10(raw))
    step = next(m * base for m in (1, 2, 2.5, 5, 10) if m * base >= raw * (1 - 1e-9))
    if integer:
        step = max(1.0, round(step))
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    value = first
    while value <= hi + step * 1e-9:
        ticks.append(0.0 if abs(value) < step * 1e-9 else value)
        value = first + len(ticks) * step
    return ticks


def _tick_label(value: float, ticks: Sequence[float]) -> str:
    """Tick text with as many decimals as the tick spacing needs (0.25 steps: two; no '0.30000000000000004')."""
    step = abs(ticks[1] - ticks[0]) if len(ticks) > 1 else abs(value) or 1.0
    decimals = next((d for d in range(7) if abs(step * 10**d - round(step * 10**d)) < 1e-6 * 10**d), 6)
    return f"{value:.{decimals}f}"


class _Frame:
    """A panel: white image, title, plot rectangle, data -> pixel mapping, axes with ticks."""

    def __init__(self, size: tuple[int, int], title: str, xlabel: str, ylabel: str, left: int = 52,
                 legend: Sequence[tuple[str, tuple[int, int, int], str]] = ()):  # fmt: skip
        from PIL import Image, ImageDraw

        self.image = Image.new("RGB", size, (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image, "RGBA")  # RGBA: translucent fills blend
        self.font, self.small, self.bold = load_font(12), load_font(11), load_font(14)
        self.size = size
        self.draw.text((8, 6), title, fill=(0, 0, 0), font=self.bold)
        # x0, y0, x1, y1 of the plot area; a legend gets its own row under the title, so it
        # never hides a bar
        self.rect = (left, 48 if legend else 30, size[0] - 14, size[1] - 42)
        if legend:
            self._legend(legend)
        if xlabel:
            w = self.draw.textlength(xlabel, font=self.font)
            self.draw.text(((self.rect[0] + self.rect[2] - w) / 2, size[1] - 18), xlabel, fill=_AXIS, font=self.font)
        if ylabel:
            self._vertical_text(ylabel, 4, (self.rect[1] + self.rect[3]) / 2)
        self.xlim = (0.0, 1.0)
        self.ylim = (0.0, 1.0)

    def _vertical_text(self, text: str, x: float, y_centre: float) -> None:
        from PIL import Image, ImageDraw

        w = int(self.draw.textlength(text, font=self.font)) + 2
        strip = Image.new("RGB", (w, 16), (255, 255, 255))
        ImageDraw.Draw(strip).text((1, 1), text, fill=_AXIS, font=self.font)
        strip = strip.rotate(90, expand=True)
        self.image.paste(strip, (int(x), int(y_centre - w / 2)))

    def px(self, x: float, y: float) -> tuple[float, float]:
        (x0, y0, x1, y1), (a, b), (c, d) = self.rect, self.xlim, self.ylim
        return x0 + (x - a) / (b - a) * (x1 - x0), y1 - (y - c) / (d - c) * (y1 - y0)

    def axes(self, xticks: Sequence[float], yticks: Sequence[float], xtick_labels: Sequence[str] | None = None,
             ytick_labels: Sequence[str] | None = None, grid: bool = True) -> None:  # fmt: skip
        """Ticks with numbers on both axes (labels default to the values) and the axis lines."""
        x0, y0, x1, y1 = self.rect
        xlabels = xtick_labels if xtick_labels is not None else [_tick_label(v, xticks) for v in xticks]
        ylabels = ytick_labels if ytick_labels is not None else [_tick_label(v, yticks) for v in yticks]
        for value, text in zip(yticks, ylabels, strict=True):
            _, y = self.px(self.xlim[0], value)
            if grid:
                self.draw.line([(x0, y), (x1, y)], fill=_GRID)
            self.draw.line([(x0 - 4, y), (x0, y)], fill=_AXIS)
            w = self.draw.textlength(text, font=self.small)
            self.draw.text((x0 - 6 - w, y - 7), text, fill=_AXIS, font=self.small)
        for value, text in zip(xticks, xlabels, strict=True):
            x, _ = self.px(value, self.ylim[0])
            self.draw.line([(x, y1), (x, y1 + 4)], fill=_AXIS)
            w = self.draw.textlength(text, font=self.small)
            self.draw.text((min(max(0, x - w / 2), self.size[0] - w - 1), y1 + 6), text, fill=_AXIS, font=self.small)
        self.draw.line([(x0, y1), (x1, y1)], fill=_AXIS)
        self.draw.line([(x0, y0), (x0, y1)], fill=_AXIS)

    def _legend(self, entries: Sequence[tuple[str, tuple[int, int, int], str]]) -> None:
        """(text, colour, "box" | "line" | "dash") entries in one row under the title."""
        x, y = float(self.rect[0]), 27
        for text, colour, kind in entries:
            if kind == "box":
                self.draw.rectangle([x, y + 3, x + 14, y + 12], fill=colour)
            else:
                for a in range(0, 16, 6 if kind == "dash" else 16):
                    self.draw.line([(x + a, y + 8), (x + min(a + (3 if kind == "dash" else 16), 16), y + 8)],
                                   fill=colour, width=2)  # fmt: skip
            self.draw.text((x + 20, y + 1), text, fill=_AXIS, font=self.small)
            x += 20 + self.draw.textlength(text, font=self.small) + 14

    def message(self, text: str) -> None:
        x0, y0, x1, y1 = self.rect
        w = self.draw.textlength(text, font=self.font)
        self.draw.text(((x0 + x1 - w) / 2, (y0 + y1) / 2 - 7), text, fill=_GUIDE, font=self.font)


def _count_ticks(top: float) -> tuple[float, list[float]]:
    """y limit and integer count ticks for counts up to `top`."""
    ticks = nice_ticks(0, max(1.0, top), 5, integer=True)
    return max(ticks[-1], top * 1.08, 1.0), ticks


def histogram_panel(size: tuple[int, int], series: Sequence[tuple[str, np.ndarray, tuple[int, int, int]]], *,
                    bins: int, value_range: tuple[float, float], title: str, xlabel: str, ylabel: str = "count",
                    curve: tuple[str, np.ndarray, np.ndarray] | None = None,
                    vlines: Sequence[tuple[str, float]] = (), xticks: Sequence[float] | None = None):  # fmt: skip
    """A histogram panel: one or more series of values on the same bins.

    Args:
        size: (width, height) px.
        series: (label, (n,) values, RGB); one series is drawn as solid bars, several as
            translucent bars with outlines and a legend. NaNs are dropped; values outside
            value_range are counted in the end bins (so none is silently lost).
        bins, value_range: equal-width bins over [lo, hi].
        curve: (label, x, y) drawn as a line in data units (e.g. an expected count per bin).
        vlines: (label, x) dashed vertical guides (e.g. a config range); the first label goes
            into the legend.
        xticks: tick values of the x axis (default: round numbers over value_range).

    Returns:
        A PIL RGB image of `size`.
    """
    lo, hi = value_range
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, bins + 1)
    counts = []
    for _, values, _ in series:
        v = np.asarray(values, dtype=np.float64)
        v = np.clip(v[np.isfinite(v)], lo, hi)
        counts.append(np.histogram(v, bins=edges)[0])
    top = max([c.max() for c in counts if c.size] + [0])
    if curve is not None:
        top = max(top, float(np.nanmax(curve[2])) if len(curve[2]) else 0)
    total = sum(int(c.sum()) for c in counts)
    overlaid = len(series) > 1
    entries = [(label, colour, "box") for label, _, colour in series] if overlaid else []
    if vlines:
        entries.append((vlines[0][0], _GUIDE, "dash"))
    if curve is not None:
        entries.append((curve[0], _CURVE, "line"))
    frame = _Frame(size, f"{title}  (n={total})" if len(series) == 1 else title, xlabel, ylabel, legend=entries)
    frame.xlim = (lo, hi)
    ylim, yticks = _count_ticks(top)
    frame.ylim = (0.0, ylim)
    frame.axes(list(xticks) if xticks is not None else nice_ticks(lo, hi, 7), yticks)
    if total == 0:
        frame.message("no data")
    for (_, _, colour), c in zip(series, counts, strict=True):
        for k, count in enumerate(c):
            if count == 0:
                continue
            xa, ya = frame.px(edges[k], count)
            xb, yb = frame.px(edges[k + 1], 0)
            if overlaid:
                frame.draw.rectangle([xa, ya, xb - 1, yb], fill=(*colour, 90), outline=colour)
            else:
                frame.draw.rectangle([xa + 1, ya, xb - 1, yb], fill=colour)
        if not overlaid and len(c) <= 24:  # few bins: print each count above its bar
            for k, count in enumerate(c):
                if count:
                    xa, ya = frame.px((edges[k] + edges[k + 1]) / 2, count)
                    text = str(int(count))
                    w = frame.draw.textlength(text, font=frame.small)
                    frame.draw.text((xa - w / 2, ya - 13), text, fill=_AXIS, font=frame.small)
    for _, x in vlines:
        if lo <= x <= hi:
            xa, ya = frame.px(x, ylim)
            yb = frame.rect[3]
            for y in np.arange(ya, yb, 8):
                frame.draw.line([(xa, y), (xa, min(y + 4, yb))], fill=_GUIDE, width=2)
    if curve is not None:
        _, x, y = curve
        frame.draw.line([frame.px(a, b) for a, b in zip(x, y, strict=True)], fill=_CURVE, width=2)
    return frame.image


def bar_panel(size: tuple[int, int], labels: Sequence[str], counts: Sequence[int], *, title: str,
              xlabel: str = "", horizontal: bool = False, colour: tuple[int, int, int] = _BAR):  # fmt: skip
    """A bar chart of counts per category, each bar with its count printed.

    Args:
        horizontal: bars to the right with category names on the left (for long names,
            e.g. classes); else vertical bars with the labels under them.

    Returns:
        A PIL RGB image of `size`.
    """
    counts = [int(c) for c in counts]
    top = max(counts, default=0)
    total = sum(counts)
    if not horizontal:
        frame = _Frame(size, f"{title}  (n={total})", xlabel, "count")
        frame.xlim = (-0.5, len(counts) - 0.5) if counts else (0.0, 1.0)
        ylim, yticks = _count_ticks(top)
        frame.ylim = (0.0, ylim)
        frame.axes(list(range(len(counts))), yticks, xtick_labels=list(labels))
        for k, count in enumerate(counts):
            xa, ya = frame.px(k - 0.4, count)
            xb, yb = frame.px(k + 0.4, 0)
            if count:
                frame.draw.rectangle([xa, ya, xb, yb], fill=colour)
            text = str(count)
            w = frame.draw.textlength(text, font=frame.small)
            frame.draw.text(((xa + xb - w) / 2, ya - 13), text, fill=_AXIS, font=frame.small)
        if not counts:
            frame.message("no data")
        return frame.image
    from PIL import ImageDraw

    probe = ImageDraw.Draw(_Frame((1, 1), "", "", "").image)
    left = int(max((probe.textlength(s, font=load_font(11)) for s in labels), default=0)) + 12
    frame = _Frame(size, f"{title}  (n={total})", xlabel or "count", "", left=min(left, size[0] // 2))
    xlim, xticks = _count_ticks(top)
    frame.xlim, frame.ylim = (0.0, xlim * 1.06), (len(counts) - 0.5, -0.5) if counts else (1.0, 0.0)
    frame.axes(xticks, [], grid=False)
    x0, y0, _, y1 = frame.rect
    for value in xticks:
        x, _ = frame.px(value, 0)
        frame.draw.line([(x, y0), (x, y1 - 1)], fill=_GRID)
    bar_h = (y1 - y0) / max(1, len(counts))
    for k, (label, count) in enumerate(zip(labels, counts, strict=True)):
        yc = y0 + (k + 0.5) * bar_h
        half = max(1.0, min(9.0, 0.38 * bar_h))
        xb, _ = frame.px(count, 0)
        if count:
            frame.draw.rectangle([x0 + 1, yc - half, xb, yc + half], fill=colour)
        frame.draw.text((xb + 4, yc - 7), str(count), fill=_AXIS, font=frame.small)
        w = frame.draw.textlength(label, font=frame.small)
        frame.draw.text((x0 - 6 - w, yc - 7), label, fill=_AXIS, font=frame.small)
    if not counts:
        frame.message("no data")
    return frame.image


def _colour_map(t: np.ndarray) -> np.ndarray:
    """(*,) values in [0, 1] -> (*, 3) uint8 RGB on a perceptually ordered dark-blue -> yellow ramp."""
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
    pos = np.clip(t, 0, 1) * (len(stops) - 1)
    i = np.minimum(pos.astype(int), len(stops) - 2)
    f = (pos - i)[..., None]
    return (stops[i] * (1 - f) + stops[i + 1] * f).round().astype(np.uint8)


def heatmap_panel(size: tuple[int, int], counts: np.ndarray, xedges: np.ndarray, yedges: np.ndarray, *, title: str,
                  xlabel: str, ylabel: str, xticks: Sequence[float] | None = None,
                  yticks: Sequence[float] | None = None, ytick_labels: Sequence[str] | None = None):  # fmt: skip
    """A 2D histogram: counts (len(xedges) - 1, len(yedges) - 1) as coloured cells, empty cells grey,
    with a colour bar of counts on the right.

    Returns:
        A PIL RGB image of `size`.
    """
    counts = np.asarray(counts)
    frame = _Frame((size[0] - 58, size[1]), f"{title}  (n={int(counts.sum())})", xlabel, ylabel)
    frame.xlim = (float(xedges[0]), float(xedges[-1]))
    frame.ylim = (float(yedges[0]), float(yedges[-1]))
    top = max(1, int(counts.max()) if counts.size else 1)
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            xa, ya = frame.px(xedges[i], yedges[j + 1])
            xb, yb = frame.px(xedges[i + 1], yedges[j])
            colour = (236, 236, 236) if counts[i, j] == 0 else tuple(int(c) for c in _colour_map(counts[i, j] / top))
            frame.draw.rectangle([xa, ya, xb, yb], fill=colour, outline=(255, 255, 255))
    xt = list(xticks) if xticks is not None else nice_ticks(frame.xlim[0], frame.xlim[1])
    yt = list(yticks) if yticks is not None else nice_ticks(frame.ylim[0], frame.ylim[1])
    frame.axes(xt, yt, ytick_labels=ytick_labels, grid=False)
    # the colour bar: a wider image, the frame on the left
    from PIL import Image, ImageDraw

    image = Image.new("RGB", size, (255, 255, 255))
    image.paste(frame.image, (0, 0))
    draw = ImageDraw.Draw(image)
    x0, y0, y1 = size[0] - 50, frame.rect[1], frame.rect[3]
    for y in range(int(y0), int(y1) + 1):
        colour = tuple(int(c) for c in _colour_map(np.array((y1 - y) / max(1, y1 - y0))))
        draw.line([(x0, y), (x0 + 10, y)], fill=colour)
    draw.rectangle([x0, y0, x0 + 10, y1], outline=_AXIS)
    for value in nice_ticks(0, top, 5, integer=True):
        y = y1 - value / top * (y1 - y0)
        draw.line([(x0 + 10, y), (x0 + 13, y)], fill=_AXIS)
        draw.text((x0 + 15, y - 7), str(int(value)), fill=_AXIS, font=frame.small)
    draw.text((x0 - 4, y1 + 6), "count", fill=_AXIS, font=frame.small)
    return image


# ----------------------------------------------------------------------------- the sheet


def _panels(stats: dict[str, Any]) -> list:
    """The panels of the stats sheet, in reading order."""
    size = PANEL_SIZE
    n = stats["instances"]
    t_z = stats["t_z"]
    z_range = stats["z_range"]
    lo = min([*t_z.tolist(), *(z_range or [])], default=0.0)
    hi = max([*t_z.tolist(), *(z_range or [])], default=1.0)
    pad = 0.04 * (hi - lo) if hi > lo else 0.05
    panels = [
        histogram_panel(size, [("t_z", t_z, _BAR)], bins=20, value_range=(lo - pad, hi + pad),
                        title="depth t_z", xlabel="t_z (m)",
                        vlines=[("pose.z range", z) for z in z_range] if z_range else ()),
    ]  # fmt: skip
    lateral = np.abs(np.concatenate([stats["t_x"], stats["t_y"]]))
    r = float(lateral.max()) * 1.05 if lateral.size else 0.1
    panels.append(
        histogram_panel(size, [("t_x", stats["t_x"], _BAR), ("t_y", stats["t_y"], _BAR_2)], bins=20,
                        value_range=(-r, r), title=f"lateral offset  (n={n} each)", xlabel="t_x, t_y (m)")
    )  # fmt: skip
    offset = stats["centre_offset_px"]
    finite = offset[np.isfinite(offset)]
    panels.append(
        histogram_panel(size, [("offset", offset, _BAR)], bins=20,
                        value_range=(0.0, float(finite.max()) * 1.05 if finite.size else 1.0),
                        title="projected centre to principal point", xlabel="|K t - (cx, cy)| (px)")
    )  # fmt: skip
    az_edges = np.linspace(-180.0, 180.0, 25)
    sin_edges = np.linspace(-1.0, 1.0, 13)  # equal-area bands: uniform directions fill them evenly
    sin_el = np.sin(np.radians(stats["view_elevation_deg"]))
    grid, _, _ = np.histogram2d(stats["view_azimuth_deg"], sin_el, bins=[az_edges, sin_edges])
    el_ticks = [-90, -45, -20, 0, 20, 45, 90]
    panels.append(
        heatmap_panel(size, grid, az_edges, sin_edges, title="view direction in object frame",
                      xlabel=f"azimuth of -R^T t (deg); uniform: {n / grid.size:.2g} per cell",
                      ylabel="elevation (deg, equal-area)",
                      xticks=[-180, -90, 0, 90, 180], yticks=[math.sin(math.radians(e)) for e in el_ticks],
                      ytick_labels=[str(e) for e in el_ticks])
    )  # fmt: skip
    bins = 18
    a = np.linspace(0.0, math.pi, 181)
    expected = n * (math.pi / bins) * rotation_angle_density(a)
    panels.append(
        histogram_panel(size, [("angle", stats["rotation_angle_deg"], _BAR)], bins=bins, value_range=(0.0, 180.0),
                        title="rotation angle of R", xlabel="angle (deg)", xticks=range(0, 181, 30),
                        curve=("uniform SO(3): (1 - cos a) / pi", np.degrees(a), expected))
    )  # fmt: skip
    panels.append(
        histogram_panel(size, [("visib", stats["visib_fract"], _BAR)], bins=20, value_range=(0.0, 1.0),
                        title="visib_fract (BOP)", xlabel="visible / full silhouette pixels")
    )  # fmt: skip
    min_in_view = stats["min_in_view"]
    panels.append(
        histogram_panel(size, [("in view", stats["in_view_fract"], _BAR)], bins=20, value_range=(0.0, 1.0),
                        title="in_view_fract", xlabel="silhouette pixels inside the image / all",
                        vlines=[("pose.min_in_view", min_in_view)] if min_in_view is not None else ())
    )  # fmt: skip
    per_image = stats["objects_per_image"]
    # every count the config allows gets a bar, so a count never drawn shows as a 0
    allowed = stats["count_range"] or [1, 1]
    values = list(range(min([allowed[0], *per_image.tolist()]), max([allowed[1], *per_image.tolist()]) + 1))
    panels.append(
        bar_panel(size, [str(v) for v in values], [int((per_image == v).sum()) for v in values],
                  title="objects per image", xlabel="instances in the image")
    )  # fmt: skip
    classes = stats["class_counts"]
    panels.append(
        bar_panel(size, list(classes), list(classes.values()), title="instances per class", horizontal=True)
    )  # fmt: skip
    panels += _brightness_panels(stats)
    return panels


# The exposure targets of docs/exposure.md, drawn as guides: median object brightness in
# [90, 170] (real LINEMOD-Occlusion test images: 131), clipped share p90 <= 5 % (real: 1 %).
BRIGHTNESS_TARGET = (90.0, 170.0)
CLIPPED_P90_TARGET = 0.05


def _brightness_panels(stats: dict[str, Any]) -> list:
    """Per-instance object brightness and clipped share, with their summary figures."""
    summary = stats["brightness"]
    median, p90 = summary["brightness_median"], summary["clipped_share_p90"]
    exposure = stats.get("exposure") or {}
    mode = exposure.get("mode", "none recorded")
    figure = f"median {median:.0f}" if math.isfinite(median) else "not measured"
    brightness = histogram_panel(
        PANEL_SIZE, [("brightness", stats["brightness_median_px"], _BAR)], bins=32, value_range=(0.0, 256.0),
        title=f"object brightness: {figure}", xlabel=f"median max(r, g, b) in mask_visib (exposure: {mode})",
        vlines=[("target 90-170", v) for v in BRIGHTNESS_TARGET], xticks=range(0, 257, 32),
    )  # fmt: skip
    figure = f"p90 {100 * p90:.1f} %" if math.isfinite(p90) else "not measured"
    guides = [("target p90 <= 5 %", CLIPPED_P90_TARGET)]
    if math.isfinite(p90):
        guides.append(("p90", p90))
    clipped = histogram_panel(
        PANEL_SIZE, [("clipped", stats["clipped_share"], _BAR)], bins=20, value_range=(0.0, 1.0),
        title=f"clipped share: {figure}", xlabel=f"share of mask_visib pixels with max(r, g, b) >= {CLIP_LEVEL}",
        vlines=guides,
    )  # fmt: skip
    return [brightness, clipped]


def stats_summary(stats: dict[str, Any]) -> dict[str, Any]:
    """The JSON-ready figures of `dataset_stats`: counts, the exposure and its measure.

    Returns:
        {"images", "instances", "class_counts", "exposure" (the config's section or None),
        "brightness": brightness_summary, "brightness_target": [90, 170],
        "clipped_share_p90_target": 0.05, "per_instance": {"keys" (the image's key per
        instance), "class_names", "brightness_median_px", "clipped_share"} (NaN as null)}.
    """
    per_image_keys = [
        k for k, n in zip(stats["keys"], stats["objects_per_image"].tolist(), strict=True) for _ in range(n)
    ]

    def plain(values: np.ndarray) -> list[float | None]:
        return [float(v) if math.isfinite(v) else None for v in values.tolist()]

    b = stats["brightness"]
    return {
        "images": stats["images"],
        "instances": stats["instances"],
        "class_counts": stats["class_counts"],
        "exposure": stats["exposure"],
        "skipped": {"samples": skipped.samples, "shards": skipped.shards}
        if (skipped := stats.get("skipped"))
        else None,
        "brightness": {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in b.items()},
        "brightness_target": list(BRIGHTNESS_TARGET),
        "clipped_share_p90_target": CLIPPED_P90_TARGET,
        "per_instance": {
            "keys": per_image_keys,
            "class_names": stats["class_names"],
            "brightness_median_px": plain(stats["brightness_median_px"]),
            "clipped_share": plain(stats["clipped_share"]),
        },
    }


def write_stats(
    dataset_dir: str | Path, out_png: str | Path, split: str | None = None, on_error: str = "raise"
) -> Path:
    """Write the dataset's statistics (see the module docstring) as one PNG of panels, and
    their figures (`stats_summary`) beside it as JSON (the PNG's path with suffix .json).

    Returns:
        The PNG path; the sheet is COLUMNS panels of PANEL_SIZE wide, below a header of
        HEADER_HEIGHT px: (3 * 440, 34 + 4 * 300) for the eleven panels. Under on_error
        "skip" the count of skipped samples goes to stderr.

    Raises:
        as `dataset_stats`.
    """
    from PIL import Image, ImageDraw

    stats = dataset_stats(dataset_dir, split, on_error=on_error)
    if stats["skipped"]:
        print(f"synthgen stats: {stats['skipped'].summary()}", file=sys.stderr)
    panels = _panels(stats)
    rows = math.ceil(len(panels) / COLUMNS)
    sheet = Image.new("RGB", (COLUMNS * PANEL_SIZE[0], HEADER_HEIGHT + rows * PANEL_SIZE[1]), (255, 255, 255))
    for i, panel in enumerate(panels):
        sheet.paste(panel, ((i % COLUMNS) * PANEL_SIZE[0], HEADER_HEIGHT + (i // COLUMNS) * PANEL_SIZE[1]))
    draw = ImageDraw.Draw(sheet)
    root = Path(dataset_dir)
    classes = sum(1 for c in stats["class_counts"].values() if c)
    header = (
        f"{root.name}{f' (split {split})' if split else ''}: {stats['images']} images, "
        f"{stats['instances']} instances, {classes} {'class' if classes == 1 else 'classes'} with instances"
    )
    b = stats["brightness"]
    if math.isfinite(b["brightness_median"]):
        header += (
            f"; object brightness median {b['brightness_median']:.0f}, "
            f"clipped share p90 {100 * b['clipped_share_p90']:.1f} %"
        )
    draw.text((8, 8), header, fill=(0, 0, 0), font=load_font(16))
    for k in range(1, rows):
        y = HEADER_HEIGHT + k * PANEL_SIZE[1]
        draw.line([(0, y), (sheet.size[0], y)], fill=(210, 210, 210))
    for k in range(1, COLUMNS):
        x = k * PANEL_SIZE[0]
        draw.line([(x, HEADER_HEIGHT), (x, sheet.size[1])], fill=(210, 210, 210))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out, sheet)
    write_json_atomic(out.with_suffix(".json"), stats_summary(stats))
    return out
