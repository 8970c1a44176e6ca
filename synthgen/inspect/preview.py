"""A contact sheet of rendered samples with their pose annotations drawn on top.

Each tile is one sample's image with, per instance: the model's 3D bounding box
(models/models_info.json, mm -> m) moved by the stored pose [R|t] and projected with the
stored K (12 edges, one colour per instance), the object's axes from the model origin
(x red, y green, z blue, half a diameter long) and a label "class visib_fract". If the
box sits on the object in every tile, poses, intrinsics, units and models agree.

Geometry is clipped, not dropped: box and axis segments are cut at a near plane in
front of the camera (a point behind the camera has no projection) and then at the tile's
borders, so boxes of truncated objects are drawn up to the image edge.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from synthgen.core.files import write_image_atomic
from synthgen.core.fonts import load_font
from synthgen.core.geometry import BOX_EDGES, NEAR_M, project_points, project_segments, transform_points
from synthgen.dataset.bop_io import MM_PER_M, box_corners_model
from synthgen.dataset.manifest import ShardEntry, dataset_shards, instance_class_names, load_models_info

if TYPE_CHECKING:
    from synthgen.dataset.shards import DecodedSample, SkippedSamples

__all__ = [
    "AXIS_COLOURS",
    "CAPTION_HEIGHT",
    "GAP",
    "HEADER_HEIGHT",
    "INSTANCE_COLOURS",
    "draw_tile",
    "project_box",
    "sheet_size",
    "write_preview",
]

# Box colours: bright, and none of them the pure red/green/blue of the axes.
INSTANCE_COLOURS: tuple[tuple[int, int, int], ...] = (
    (255, 215, 0),
    (0, 229, 255),
    (255, 64, 255),
    (255, 140, 0),
    (170, 255, 60),
    (255, 120, 180),
    (160, 130, 255),
    (255, 255, 255),
)
AXIS_COLOURS: tuple[tuple[int, int, int], ...] = ((235, 30, 30), (30, 210, 30), (40, 100, 255))
HEADER_HEIGHT = 24  # sheet title
CAPTION_HEIGHT = 16  # per tile: key, split, instance count
GAP = 4  # white border between tiles


# ----------------------------------------------------------------------------- geometry


def project_box(K: np.ndarray, R: np.ndarray, t: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """The box corners of a models_info entry under pose [R|t], projected with K.

    Args:
        K: (3, 3) pinhole intrinsics (pixels). R: (3, 3), t: (3,) metres, x_cam = R x + t.
        info: a models_info.json entry (mm).

    Returns:
        (8, 2) float64 pixel coordinates (u, v) of the corners (order of `box_corners_model`);
        rows of corners not in front of the camera (z <= 1 mm) are NaN.
    """
    cam = transform_points(box_corners_model(info), R, np.asarray(t, dtype=np.float64))
    uv = np.full((8, 2), np.nan)
    front = cam[:, 2] > NEAR_M
    if front.any():
        uv[front] = project_points(cam[front], K)
    return uv


# ----------------------------------------------------------------------------- drawing


def draw_tile(sample: DecodedSample, models_info: dict[int, dict[str, Any]], tile_width: int = 320):
    """One sample's image scaled to `tile_width`, with boxes, axes and labels drawn on it.

    Args:
        sample: a decoded sample (synthgen.dataset.shards.decode_sample).
        models_info: `load_models_info` of the dataset (obj_id -> entry, mm).

    Returns:
        A PIL RGB image of (tile_width, round(H * tile_width / W)). Instance k's box is drawn in
        INSTANCE_COLOURS[k % len(INSTANCE_COLOURS)]; an obj_id missing from models_info gets
        no box and a label saying so.
    """
    from PIL import Image, ImageDraw

    image = sample.image
    height, width = image.shape[:2]
    scale = tile_width / width
    size = (tile_width, max(1, round(height * scale)))
    tile = Image.fromarray(image).resize(size, Image.Resampling.BILINEAR)
    draw = ImageDraw.Draw(tile)
    line = max(1, round(tile_width / 200))
    font = load_font(max(9, min(13, tile_width // 28)))
    K = np.asarray(sample.K, dtype=np.float64)
    names = instance_class_names(sample.obj_ids, sample.synthgen)
    labels = []
    for k, (obj_id, (R, t)) in enumerate(zip(sample.obj_ids, sample.poses, strict=True)):
        colour = INSTANCE_COLOURS[k % len(INSTANCE_COLOURS)]
        visib = sample.gt_info[k].get("visib_fract") if k < len(sample.gt_info) else None
        text = f"{names[k]} {visib:.2f}" if isinstance(visib, int | float) else names[k]
        info = models_info.get(int(obj_id))
        if info is None:  # still say which instance it is, at its projected origin
            origin = project_segments(np.vstack([t, t]), [(0, 1)], K, scale, size)[0]
            labels.append((f"{text} (no model {obj_id})", colour, origin[0] if origin else None))
            continue
        corners = transform_points(box_corners_model(info), R, t)
        placed = [s for s in project_segments(corners, BOX_EDGES, K, scale, size) if s is not None]
        for a, b in placed:
            draw.line([a, b], fill=colour, width=line)
        length = 0.5 * float(info["diameter"]) / MM_PER_M
        axes = np.vstack([t, t + length * R.T[0], t + length * R.T[1], t + length * R.T[2]])
        for axis, seg in enumerate(project_segments(axes, [(0, 1), (0, 2), (0, 3)], K, scale, size)):
            if seg is not None:
                draw.line(list(seg), fill=AXIS_COLOURS[axis], width=line)
        anchor = None
        if placed:
            pts = np.array([p for seg in placed for p in seg])
            anchor = (float(pts[:, 0].min()), float(pts[:, 1].min()))
        labels.append((text, colour, anchor))
    # labels last, so no box is drawn over one; each above its box's top-left, kept inside the
    # tile, and moved down past labels already placed so that none hides another
    taken: list[tuple[float, float, float, float]] = []
    for text, colour, anchor in labels:
        if anchor is None:
            continue
        x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
        w, h = x1 - x0 + 4, y1 - y0 + 3
        x = min(max(0.0, anchor[0]), size[0] - w)
        y = anchor[1] - h - 1 if anchor[1] - h - 1 >= 0 else anchor[1] + 1
        for _ in range(len(taken) + 1):
            y = min(max(0.0, y), size[1] - h)
            hit = [r for r in taken if x < r[2] and r[0] < x + w and y < r[3] and r[1] < y + h]
            if not hit:
                break
            y = max(r[3] for r in hit) + 1
        taken.append((x, y, x + w, y + h))
        draw.rectangle([x, y, x + w - 1, y + h - 1], fill=(0, 0, 0))
        draw.text((x + 2 - x0, y + 1 - y0), text, fill=colour, font=font)
    return tile


def sheet_size(n: int, image_size: tuple[int, int], tile_width: int = 320, columns: int = 4) -> tuple[int, int]:
    """(width, height) px of a contact sheet of n tiles of images of image_size (W, H).

    width = c * tile_width + (c + 1) * GAP with c = min(columns, n);
    height = HEADER_HEIGHT + r * (CAPTION_HEIGHT + tile_height + GAP) with r = ceil(n / c),
    tile_height = round(H * tile_width / W).
    """
    cols = max(1, min(columns, n))
    rows = max(1, math.ceil(n / cols))
    tile_height = max(1, round(image_size[1] * tile_width / image_size[0]))
    return cols * tile_width + (cols + 1) * GAP, HEADER_HEIGHT + rows * (CAPTION_HEIGHT + tile_height + GAP)


def _chosen_samples(
    shards: list[ShardEntry], n: int, pick: str, skipped: SkippedSamples
) -> Iterator[tuple[ShardEntry, DecodedSample]]:
    """Decode the n samples to show: the first n, or n spread evenly over the dataset's keys;
    bad samples go to `skipped` (raised, or left out and counted)."""
    from synthgen.dataset.shards import SampleError, decode_sample, iter_shard

    if pick not in ("spread", "first"):
        raise ValueError(f"pick: {pick!r} (expected 'spread' or 'first')")
    wanted: set[tuple[int, str]] | None = None
    if pick == "spread" and all(e.keys is not None for e in shards):
        flat = [(s, key) for s, e in enumerate(shards) for key in e.keys]
        if len(flat) > n:
            wanted = {flat[i] for i in np.unique(np.round(np.linspace(0, len(flat) - 1, n)).astype(int))}
    shown = 0
    for s, entry in enumerate(shards):
        if wanted is not None and not any(w[0] == s for w in wanted):
            continue
        for key, members in iter_shard(entry.path, skipped.handle):
            if wanted is not None and (s, key) not in wanted:
                continue
            try:
                decoded = decode_sample(members, source=f"{entry.path}:{key}", key=key)
            except SampleError as exc:
                skipped.handle(exc)
                continue
            yield entry, decoded
            shown += 1
            if shown >= n:
                return


def write_preview(dataset_dir: str | Path, out_png: str | Path, n: int = 16, split: str | None = None,
                  tile_width: int = 320, columns: int = 4, pick: str = "spread",
                  on_error: str = "raise") -> Path:  # fmt: skip
    """Write a contact sheet of n samples of a dataset with their 3D boxes, axes and labels.

    Args:
        dataset_dir: a folder written by `synthgen render` (or any bop-webdataset folder
            with shard-*.tar and models/models_info.json).
        out_png: the PNG to write (parent folders are created).
        n: samples to show (fewer if the dataset has fewer).
        split: only this split (default: all, in shard order).
        tile_width: width of each tile in px; heights keep the image aspect.
        columns: tiles per row.
        pick: "spread" (n keys evenly spread over the dataset, first and last included)
            or "first" (the first n in shard order).
        on_error: a bad sample or corrupt shard: "raise", or "skip" (left out, so the
            sheet may show fewer; the count goes to stderr).

    Returns:
        The PNG path; its size is `sheet_size(shown, (W, H), tile_width, columns)`.

    Raises:
        FileNotFoundError: no shards or no models folder. ValueError: unknown split,
            n < 1, or an empty dataset. synthgen.dataset.shards.ShardError: under on_error
            "raise", a corrupt shard or (SampleError) a bad sample, naming shard, key and member.
    """
    from PIL import Image, ImageDraw

    from synthgen.dataset.shards import SkippedSamples

    skipped = SkippedSamples(on_error)

    if n < 1:
        raise ValueError(f"n: {n} (expected at least 1 sample)")
    root = Path(dataset_dir)
    models_info = load_models_info(root)
    shards = dataset_shards(root, split)
    tiles = [(entry, sample, draw_tile(sample, models_info, tile_width)) for entry, sample in
             _chosen_samples(shards, n, pick, skipped)]  # fmt: skip
    if skipped:
        print(f"synthgen preview: {skipped.summary()}", file=sys.stderr)
    if not tiles:
        raise ValueError(f"{root}: no samples" + (f" in split {split!r}" if split else ""))
    image_h, image_w = tiles[0][1].image.shape[:2]
    width, height = sheet_size(len(tiles), (image_w, image_h), tile_width, columns)
    cols = max(1, min(columns, len(tiles)))
    tile_h = max(1, round(image_h * tile_width / image_w))
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    total = sum(len(e.keys) for e in shards) if all(e.keys is not None for e in shards) else None
    title = f"{root.name}: {len(tiles)} of {total if total is not None else '?'} samples"
    title += f", split {split}" if split else ""
    legend = "   box: models_info bbox under the stored pose; axes x red, y green, z blue; label: class visib_fract"
    title_font = load_font(13)
    if draw.textlength(title + legend, font=title_font) <= width - 2 * GAP:
        title += legend
    draw.text((GAP, 5), title, fill=(0, 0, 0), font=title_font)
    caption_font = load_font(11)
    for i, (entry, sample, tile) in enumerate(tiles):
        x = GAP + (i % cols) * (tile_width + GAP)
        y = HEADER_HEIGHT + (i // cols) * (CAPTION_HEIGHT + tile_h + GAP)
        caption = f"{sample.key}" + (f" ({entry.split})" if entry.split else "")
        caption += f"  {len(sample.obj_ids)} obj"
        draw.text((x + 1, y + 2), caption, fill=(40, 40, 40), font=caption_font)
        if tile.size != (tile_width, tile_h):  # a sample of another size than the first: fit it in
            tile = tile.resize((tile_width, tile_h), Image.Resampling.BILINEAR)
        sheet.paste(tile, (x, y + CAPTION_HEIGHT))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out, sheet)
    return out
