"""The refinement's costs: crop renders, MARN's forward and training step, waiting for renders, fps.

    .venv/bin/python -m bench.refine --data DIR [--ppn PPN_RUN] [--marn MARN_RUN] [--config tiny]
                                     [--steps 20] [--images 16] [--threads 2]

Each figure beside the baseline of the same run, printed as markdown tables:

1. Crop render per pose at the MARN crop size (train.marn.crop_render, the die or the data's classes at
   the dataset's true poses): the scene kept per class and moved (cached, what training uses)
   against the scene rebuilt per crop (the baseline).
2. MARN forward and training step (forward, L_ref + L_orth, backward, Adam) per crop, for each
   ablation variant; v1 (features only) is the baseline the flow and attention add to.
3. The share of a training step spent waiting for renders: MARN training steps from the real
   loader (train.marn.method's sample hook renders the perturbed crops) with 1 DataLoader worker
   (the renders overlap the step) against 0 workers (the baseline: the step waits for every render).
4. Frames per second of PPN alone and of PPN + 2 MARN iterations on the val split, with --ppn
   (train.run.refine_eval.detection_records; the MARN of --marn, else a fresh one: the cost does
   not depend on the weights).

Nothing here decides a test; it records what this machine does.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from train.data.objects import load_object_set
from train.data.streams import StreamOptions, make_loader
from train.marn.crop_render import CropRenderer
from train.marn.crop_window import crop_windows
from train.marn.method import SPEC as MARN_SPEC
from train.marn.network import VARIANTS
from train.marn.refine_samples import RefineSamples, process_renderer
from train.marn.refiner import render_crops
from train.method import MethodContext, StepInfo
from train.run.loop import method_loader_kwargs
from train.run.refine_eval import detection_records
from train.run.run_folder import TrainSettings, load_run, models_folder

WARMUP = 2


def _marn(data: str, config: str, variant: str, batch_size: int, workers: int):
    models = models_folder(None, data)
    ids = sorted(int(k) for k in json.loads((Path(models) / "models_info.json").read_text()))
    objects = load_object_set(models, ids, 500, 0)
    settings = TrainSettings(config=config, batch_size=batch_size, num_workers=workers, loss_points=200, augment=False,
                             method_options={"variant": variant, "flow_freeze_epochs": 0})  # fmt: skip
    context = MethodContext(settings, objects, None, torch.device("cpu"), str(models))
    return MARN_SPEC.build(MARN_SPEC.new_config(settings, len(objects)), context), settings


def render_rows(method, data: str, n: int) -> list[str]:
    """Cached against rebuilt crop renders at the dataset's first true poses, ms per pose."""
    hook: RefineSamples = method.sample_hook(True)
    loader = make_loader(data, batch_size=1, num_workers=0, split="val", shuffle_shards=False)
    poses = []
    for sample in loader:
        for i in np.flatnonzero(sample.valid[0].numpy()):
            poses.append((int(sample.obj_ids[0, i]), sample.R[0, i], sample.t[0, i], sample.K[0]))
        if len(poses) >= n + WARMUP:
            break
    rows = []
    for label, renderer in (("rebuilt (baseline)", CropRenderer(spp=hook.spp, cache_scenes=False)),
                            ("cached", CropRenderer(spp=hook.spp))):  # fmt: skip
        times = []
        for j, (obj_id, R, t, K) in enumerate(poses[: n + WARMUP]):
            corners = torch.from_numpy(method.objects.classes[method.objects.index_of(obj_id)].box_corners)
            w = crop_windows(R[None].double(), t[None].double(), K.double(), corners.double(), hook.crop_size)
            start = time.perf_counter()
            render_crops(renderer.render_many, hook.models_dir, [obj_id], R[None], t[None], w)
            if j >= WARMUP:
                times.append(time.perf_counter() - start)
        rows.append(f"| {label} | {hook.crop_size} | {hook.spp} | {1000 * statistics.mean(times):.1f} | {len(times)} |")
        renderer.close()
    return rows


def marn_rows(data: str, config: str, batch: int) -> list[str]:
    """Forward and training step per crop for each variant, on one real batch of rendered crops."""
    rows = []
    base = None
    for variant in VARIANTS:
        method, settings = _marn(data, config, variant, 4, 0)
        loader = make_loader(data, split="train", **method_loader_kwargs(method, settings, False, 8))
        batch_data = next(iter(loader))
        rows_in = method.rows(batch_data)
        n = len(rows_in)
        optimiser = torch.optim.Adam(method.model.parameters(), 1e-3)
        fwd, step = [], []
        for k in range(WARMUP + 5):
            with torch.no_grad():
                start = time.perf_counter()
                method.model(rows_in.image, rows_in.render)
                fwd.append(time.perf_counter() - start)
            start = time.perf_counter()
            terms = method.loss_terms(batch_data, None, StepInfo(k, 10, False))
            optimiser.zero_grad()
            terms["total"].backward()
            optimiser.step()
            step.append(time.perf_counter() - start)
        f = 1000 * statistics.mean(fwd[WARMUP:]) / n
        s = 1000 * statistics.mean(step[WARMUP:]) / n
        base = base or (f, s)
        rows.append(f"| {variant} | {n} | {f:.1f} | {s:.1f} | {s / base[1]:.2f}x |")
    return rows


def wait_rows(data: str, config: str, batch: int, steps: int) -> list[str]:
    """Training steps from the real loader: seconds waiting for the next batch against computing."""
    rows = []
    for workers, label in ((0, "0 (baseline: renders inline)"), (1, "1 (renders in the worker)")):
        method, settings = _marn(data, config, "v4", batch, workers)
        loader = make_loader(data, split="train", **method_loader_kwargs(method, settings, True, 8))
        optimiser = torch.optim.Adam(method.model.parameters(), 1e-3)
        waiting = computing = 0.0
        it = iter(loader)
        for k in range(steps + WARMUP):
            start = time.perf_counter()
            batch_data = next(it)
            waited = time.perf_counter() - start
            start = time.perf_counter()
            terms = method.loss_terms(batch_data, None, StepInfo(k, steps, False))
            optimiser.zero_grad()
            terms["total"].backward()
            optimiser.step()
            if k >= WARMUP:
                waiting += waited
                computing += time.perf_counter() - start
        del it
        total = waiting + computing
        rows.append(f"| {label} | {batch} | {total / steps:.2f} | {100 * waiting / total:.1f}% |")
    return rows


def fps_rows(data: str, ppn_run: str, marn_run: str | None, config: str, images: int) -> list[str]:
    ppn = load_run(ppn_run, "cpu", "best", data=data).method
    if marn_run is not None:
        marn = load_run(marn_run, "cpu", "best", data=data).method
    else:
        marn, _ = _marn(data, config, "v4", 4, 0)
    marn.model.eval()
    kwargs = {"batch_size": 1, "num_workers": 0, "shuffle_shards": False, "options": StreamOptions(seed=0)}
    small = make_loader(data, split="val", input_size=ppn.input_size, **kwargs)
    full = make_loader(data, split="val", **kwargs)
    renderer = process_renderer(None, marn.options.spp)
    detection_records(ppn, marn, (small, full), 2, renderer.render_many, 2, progress=False)  # warm-up
    _, seconds, n = detection_records(ppn, marn, (small, full), 2, renderer.render_many, images, progress=False)
    ppn_fps = n / seconds["ppn_s"]
    both = n / (seconds["ppn_s"] + seconds["refine_s"])
    return [f"| PPN alone (baseline) | {n} | {ppn_fps:.2f} |", f"| PPN + 2 MARN iterations | {n} | {both:.2f} |"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a rendered dataset folder (train and val splits, models/)")
    p.add_argument("--ppn", help="a PPN run for the fps rows (omitted: no fps rows)")
    p.add_argument("--marn", help="a MARN run for the fps rows (default: a fresh one)")
    p.add_argument("--config", default="tiny", choices=("tiny", "full"))
    p.add_argument("--steps", type=int, default=20, help="training steps per loader setting")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--poses", type=int, default=20)
    p.add_argument("--images", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    method, _ = _marn(args.data, args.config, "v4", 4, 0)
    print(f"Machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{args.threads} threads; Mitsuba {process_renderer(None, method.options.spp).variant}; "
          f"MARN {args.config}, crop {method.marn_config.crop_size}.\n")  # fmt: skip
    print("| crop render | size | spp | ms / pose | poses |\n| --- | ---: | ---: | ---: | ---: |")
    print("\n".join(render_rows(method, args.data, args.poses)) + "\n")
    print("| variant | crops | forward ms / crop | training step ms / crop | step vs v1 |")
    print("| --- | ---: | ---: | ---: | ---: |")
    print("\n".join(marn_rows(args.data, args.config, args.batch_size)) + "\n")
    print("| DataLoader workers | images / step | s / step | waiting for renders |\n| --- | ---: | ---: | ---: |")
    print("\n".join(wait_rows(args.data, args.config, args.batch_size, args.steps)) + "\n")
    if args.ppn:
        print("| val images, batch 1 | images | frames / s |\n| --- | ---: | ---: |")
        print("\n".join(fps_rows(args.data, args.ppn, args.marn, args.config, args.images)))


if __name__ == "__main__":
    main()
