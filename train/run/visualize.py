"""A contact sheet of a run's predictions: ground-truth 3D boxes in red, predicted ones in cyan (as in
the method's Figures 3.5-3.11), each matched instance labelled with its ADD(-S) error in mm.

The run is read through train.run.run_folder.load_run and predicts through its method's interface
(train.method.Method.predict), so any registered method draws the same way.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from synthgen.core.files import write_image_atomic
from synthgen.core.fonts import load_font
from synthgen.core.geometry import BOX_EDGES, project_points, project_segments, transform_points
from train.data.decoded import ArraySample
from train.data.objects import ObjectSet
from train.data.streams import ShardStream, StreamOptions
from train.data.transforms import InputResize
from train.evaluation.evaluate import instance_records
from train.evaluation.matching import matched_estimates
from train.method import Detection
from train.run.evaluate_run import require_detector
from train.run.jobs import EvalJob
from train.run.run_folder import load_run, resolve_split

__all__ = ["draw_predictions"]

GT_COLOUR = (230, 40, 40)
PRED_COLOUR = (0, 230, 230)


@torch.no_grad()
def draw_predictions(
    run_dir: str | Path, job: EvalJob, out_png: str | Path, n: int = 8, tile_width: int = 320, columns: int = 4
) -> Path:
    """Draw the first `n` samples of job.data with a run's predictions (module docstring).

    Args:
        run_dir: a folder written by `python -m train ppn`.
        job: the dataset, split (default: "val" when the folder has one), device, checkpoint, models
            folder and on_error (train.run.jobs.EvalJob; its output fields are not used).
        out_png: where the sheet goes. n: samples to draw.
        tile_width, columns: the sheet's layout (pixels, tiles per row).

    Returns:
        The PNG's path.

    Raises:
        train.run.run_folder.RunError: no run, checkpoint or models folder. ValueError: no samples in job.data.
    """
    from PIL import Image, ImageDraw

    run = load_run(run_dir, job.device, job.checkpoint, models=job.models, data=job.data, n_points=2000)
    method = run.method
    require_detector(method, run_dir)
    split = job.split if job.split is not None else resolve_split(job.data, "val")
    resize = InputResize(method.input_size) if method.input_size is not None else (lambda sample, rng: sample)
    keep_original: dict[str, ArraySample] = {}

    def transform(sample: ArraySample, rng: np.random.Generator) -> ArraySample:
        keep_original[sample.key] = sample
        return resize(sample, rng)

    options = StreamOptions(max_objects=int(run.meta["max_objects"]), transform=transform)
    stream = ShardStream(job.data, split=split, shuffle_shards=False, on_error=job.on_error, options=options)
    font = load_font(12)
    tiles = []
    for sample in stream:
        if len(tiles) >= n:
            break
        original = keep_original.pop(sample.key)
        (dets,) = method.predict(sample.image[None], sample.K[None]).detections
        tiles.append(_tile(original, dets, sample.K, run.objects, tile_width, font))
    if not tiles:
        raise ValueError(f"{job.data}: no samples to draw")
    rows = (len(tiles) + columns - 1) // columns
    tw, th = tiles[0].size
    sheet = Image.new("RGB", (tw * min(columns, len(tiles)), th * rows + 20), (20, 20, 20))
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % columns) * tw, (i // columns) * th + 20))
    ImageDraw.Draw(sheet).text(
        (4, 3), f"{method.label}: red = ground truth, cyan = prediction; ADD(-S) per instance", fill="white", font=font
    )
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out_png, sheet)
    return out_png


def _tile(
    original: ArraySample, dets: list[Detection], K_input: torch.Tensor, objects: ObjectSet, tile_width: int, font: Any
) -> Any:
    """One sample's tile: its image scaled to tile_width, the true boxes (red), the matched predictions (cyan)
    with their ADD(-S) error, and a caption."""
    from PIL import Image, ImageDraw

    image = original.image
    K = np.asarray(original.K, np.float64)
    scale = tile_width / image.shape[1]
    size = (tile_width, round(image.shape[0] * scale))
    tile = Image.fromarray(image).resize(size, Image.Resampling.BILINEAR)
    draw = ImageDraw.Draw(tile)
    gt_classes = [objects.index_of(int(i)) for i in original.obj_ids]
    gt_t = [t for _, t in original.poses]
    estimates = matched_estimates(gt_classes, gt_t, dets, K_input.double().numpy())
    records = instance_records(objects, K, original.obj_ids, original.poses, estimates)
    for k, (R, t) in enumerate(original.poses):
        obj = objects.classes[gt_classes[k]]
        cam = transform_points(obj.box_corners, R, t)
        for a, b in (s for s in project_segments(cam, BOX_EDGES, K, scale, size) if s):
            draw.line([a, b], fill=GT_COLOUR, width=2)
        if estimates[k] is None:
            continue
        R_e, t_e = estimates[k]
        cam = transform_points(obj.box_corners, R_e, t_e)
        for a, b in (s for s in project_segments(cam, BOX_EDGES, K, scale, size) if s):
            draw.line([a, b], fill=PRED_COLOUR, width=1)
        err = records[k]["adds_m"] if obj.symmetric else records[k]["add_m"]
        u, v = project_points(np.asarray(t)[None], K)[0]
        x, y = u * scale, v * scale
        draw.text((x + 6, y - 6), f"{err * 1000:.0f} mm", fill=(255, 255, 0), font=font)
    draw.text((4, 2), f"{original.key}  {len(dets)} det / {len(original.poses)} gt", fill="white", font=font)
    return tile
