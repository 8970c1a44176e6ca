"""Online generation: does rendering while training keep up with the training step?

    .venv/bin/python -m bench.online [--scene scenes/dice.yaml] [--images 16] [--steps 12] [--out BENCHMARKS.md]

1. Online images/s: `OnlineStream` (the trainer's `--online SCENE.yaml` data) through
   make_loader with 1 and 2 DataLoader workers, each owning a renderer, for Mitsuba and
   Blender; the tiny PPN's input resize included, like the trainer's. Counted after
   every worker has delivered its first batch (start-up is reported apart).
2. What the tiny PPN's training step consumes on this machine (samples/s, forward,
   loss, backward, Adam; bench/trainer_speed.py's measurement), against the same step fed by
   a shard dataset.
3. A real online training loop (bench/trainer_speed.py's `loader_wait`: the tiny PPN trained
   on what the loader yields): the share of wall time spent waiting for data, with
   `--online-reuse` R = 0 and R = 3.

From these, BENCHMARKS.md says when online generation keeps up and when shards are the
better choice.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def online_loader(scene: str, renderer: str, workers: int, batch: int, images: int, reuse: int = 0):
    """The loader `python -m train ppn --online SCENE` builds (tiny PPN input size, augmentation on)."""
    import dataclasses

    from train.data.streams import OnlineSource, make_loader
    from train.ppn.network import ppn_config
    from train.run.run_folder import TrainSettings

    settings = dataclasses.replace(TrainSettings(), num_workers=workers, batch_size=batch)
    source = OnlineSource(scene, epoch_images=images, renderer=renderer, reuse=reuse)
    kwargs = settings.loader_kwargs(train=True, max_objects=8)
    return make_loader(source, input_size=ppn_config("tiny", 1).input_size, **kwargs)


def online_rate(scene: str, renderer: str, workers: int, images: int) -> dict:
    """Fresh images/s of the online loader (batch 1), after each worker's first image."""
    loader = online_loader(scene, renderer, workers, batch=1, images=images)
    loader.dataset.set_epoch(0)
    start = time.perf_counter()
    it = iter(loader)
    for _ in range(workers):  # one per worker: start-up, first render, kernel compilation
        next(it)
    first = time.perf_counter() - start
    t0 = time.perf_counter()
    n = 0
    for batch in it:
        n += len(batch.key)
    rate = n / (time.perf_counter() - t0)
    return {"renderer": renderer, "workers": workers, "images_per_s": rate, "startup_s": first, "timed": n}


def training_wait(scene: str, renderer: str, workers: int, steps: int, batch: int, reuse: int) -> dict:
    """Tiny-PPN training fed online: seconds waiting for data and in steps."""
    from bench.trainer_speed import loader_wait

    images = (steps + 2) * batch // (reuse + 1) + workers * batch
    loader = online_loader(scene, renderer, workers, batch=batch, images=images, reuse=reuse)
    loader.dataset.set_epoch(0)
    wait, work = loader_wait(loader, steps)
    return {"renderer": renderer, "workers": workers, "reuse": reuse, "wait_s": wait, "work_s": work,
            "wait_share": wait / (wait + work), "steps": steps, "batch": batch}  # fmt: skip


def shard_consumption(scene: str, images: int, batch: int, steps: int) -> dict:
    """The tiny PPN's step on a shard dataset rendered from the same scene: samples/s consumed, wait share."""
    from dataclasses import replace

    from bench.trainer_speed import loader_wait, ppn_timing, shard_loader
    from synthgen.dataset.pipeline import run_render
    from synthgen.scene.config import load_scene_config

    _, step_s = ppn_timing("tiny", batch, 3, "cpu")
    base = load_scene_config(scene)
    config = replace(base, output=replace(base.output, images=images, shard_size=max(1, images // 4),
                                          splits=(("train", 1.0),)))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        run_render(config, Path(tmp) / "data", workers=1, progress=False)
        wait, work = loader_wait(shard_loader(str(Path(tmp) / "data"), 1, batch), min(steps, images // batch - 2))
    return {"consumes_per_s": 1.0 / step_s, "step_s_per_image": step_s, "wait_share": wait / (wait + work)}


def main() -> None:
    import torch

    from bench.report import bench_command, machine_description, update_section

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(REPO / "scenes" / "dice.yaml"))
    parser.add_argument("--images", type=int, default=16, help="timed online images per renderer and worker count")
    parser.add_argument("--steps", type=int, default=12, help="training steps of the data-wait runs")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--renderers", nargs="+", default=["mitsuba", "blender"])
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    torch.set_num_threads(2)

    rates = []
    for renderer in args.renderers:
        for workers in (1, 2):
            rates.append(online_rate(args.scene, renderer, workers, args.images + workers))
            print(rates[-1], flush=True)
    shards = shard_consumption(args.scene, 4 * args.batch + 8, args.batch, args.steps)
    print(shards, flush=True)
    waits = []
    for reuse in (0, 3):
        waits.append(training_wait(args.scene, "mitsuba", 2, args.steps, args.batch, reuse))
        print(waits[-1], flush=True)

    heading = "## Online generation: does it keep up? (bench/online.py)"
    lines = [
        heading,
        "",
        f"Machine: {machine_description()}, no GPU; torch "
        f"{torch.__version__}, 2 threads; {time.strftime('%Y-%m-%d')}; "
        f"`{bench_command('bench.online')}`; scene {Path(args.scene).name} (640x480, fast "
        "preset), images resized to the tiny PPN's input.",
        "",
        "| renderer | DataLoader workers | fresh images/s | first image per worker, s |",
        "| --- | ---: | ---: | ---: |",
    ]
    lines += [f"| {r['renderer']} | {r['workers']} | {r['images_per_s']:.2f} | {r['startup_s']:.1f} |" for r in rates]
    lines += [
        "",
        f"The tiny PPN's training step (batch {args.batch}, CPU) consumes **{shards['consumes_per_s']:.1f} "
        f"samples/s** ({1e3 * shards['step_s_per_image']:.0f} ms per image). Fed by shards with one loader "
        f"worker it waits for data {100 * shards['wait_share']:.0f}% of the time.",
        "",
        "A real online training loop (tiny PPN, Mitsuba, 2 DataLoader workers, batch "
        f"{args.batch}, {args.steps} steps):",
        "",
        "| --online-reuse R | samples per fresh image | waiting for data | in steps |",
        "| ---: | ---: | ---: | ---: |",
    ]
    for w in waits:
        share = f"{100 * w['wait_share']:.0f}% ({w['wait_s']:.1f} s)"
        lines.append(f"| {w['reuse']} | {w['reuse'] + 1} | {share} | {w['work_s']:.1f} s |")
    best = max(r["images_per_s"] for r in rates)
    need = shards["consumes_per_s"] / best  # training samples each fresh image must serve
    lines += ["", f"The fastest online configuration here makes {best:.2f} fresh images/s; the tiny PPN consumes "
              f"{shards['consumes_per_s']:.1f} samples/s."]  # fmt: skip
    if need <= 1:
        lines.append("So online generation keeps up with the step on this machine without reuse.")
    else:
        lines.append(
            f"So online generation keeps up only when each fresh image serves about {need:.0f} training samples "
            f"(`--online-reuse {max(1, round(need) - 1)}`); without reuse the step waits for the renderer. "
            "Shards, rendered once and read at the loader's speed, are then the better choice for fast steps; "
            "online generation pays where the step is slower than a render (a bigger network, a slower "
            "device) or where a render is fast (a GPU renderer), or where never seeing an image twice matters "
            "more than the step rate."
        )
    section = "\n".join(lines) + "\n"
    update_section(args.out, heading, section)
    print(section)


if __name__ == "__main__":
    main()
