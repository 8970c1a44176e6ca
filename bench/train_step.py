"""Training step time: the real loop against a bare step of the same network, threads, waiting, layout.

    .venv/bin/python -m bench.train_step [--data DATASET_DIR] [--size cpu|tiny] [--steps 16] [--batch 8]
        [--out BENCHMARKS.md]

Each variant runs in a fresh process (OMP_WAIT_POLICY is read when torch loads) on the PPN of
--size (cpu: the two-stage PPN, the CPU default; tiny: the grid PPN) at its CPU input (320x320,
images resized from the dataset's): `python -m train ppn`'s loop
(train.run.loop.train_run, 1 DataLoader worker, online augmentation) for --steps steps, its seconds per
step and data-wait share from run.json's "step_timing"; then, in the same process, the bare step:
the same network (the method's model), one batch of the same loader, forward + PPN loss + backward
+ Adam, --steps times (median). Variants: torch threads 1 and 2, OpenMP waiting passive and active
(the default), and channels_last (the network and input in NHWC on the CPU,
train.ppn.method.CPU_CHANNELS_LAST) on and off. The input-shape rows time the network alone (encoder and decoders,
a squared-output loss, Adam) at 320x320 against 320x256: a 4:3 image padded at the bottom to a
multiple of 32, rather than stretched to a square.

Without --data it renders 16 images of scenes/dice.yaml (640x480, Mitsuba) into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (threads, OMP_WAIT_POLICY, channels_last)
VARIANTS = (
    (1, "PASSIVE", False),
    (2, "PASSIVE", False),
    (2, "ACTIVE", False),
    (1, "PASSIVE", True),
    (2, "PASSIVE", True),
)


def _median_step(step, steps: int) -> float:
    step()  # warm-up
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def child(data: str, steps: int, batch: int, threads: int, channels_last: bool, shapes: bool, size: str) -> dict:
    """One variant in this process (OMP_WAIT_POLICY already in its environment)."""
    import torch

    import train.ppn.method
    import train.ppn.two_stage
    from train.__main__ import size_schedule
    from train.data.objects import load_object_set
    from train.data.pose_stats import PoseStatistics
    from train.method import MethodContext, StepInfo
    from train.registry import get_method
    from train.run.jobs import TrainJob
    from train.run.loop import method_loader_kwargs, train_run
    from train.run.run_folder import TrainSettings, read_run_json
    from train.run.threads import apply_threads

    apply_threads(threads)
    train.ppn.method.CPU_CHANNELS_LAST = channels_last  # the network and input layout on the CPU
    train.ppn.two_stage.CPU_CHANNELS_LAST = channels_last
    settings = TrainSettings(config=size, batch_size=batch, num_workers=1, epochs=1000, val_every=0,
                             checkpoint_every=10**6, log_every=10**6, **size_schedule(size))  # fmt: skip
    result: dict = {"threads": torch.get_num_threads(), "wait_policy": os.environ.get("OMP_WAIT_POLICY")}
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        job = TrainJob(data, run, settings=settings)
        train_run(job, progress=False, stop_after_steps=steps + 1, log=lambda s: None)
        result["loop"] = read_run_json(run)["step_timing"]
        meta = read_run_json(run)
        spec = get_method("ppn")
        objects = load_object_set(meta["models"], meta["obj_ids"], settings.eval_points, settings.seed)
        stats = PoseStatistics.from_json(meta["pose_statistics"])
        net = spec.build(meta["method_config"], MethodContext(settings, objects, stats, torch.device("cpu")))
        from train.data.streams import make_loader

        kwargs = method_loader_kwargs(net, settings, True, int(meta["max_objects"]))
        loader = make_loader(data, split="train", **{**kwargs, "num_workers": 0})
        loader.dataset.set_epoch(0)
        batch_ = next(iter(loader))
    model = net.model
    optimiser = torch.optim.Adam(model.parameters(), settings.lr)
    targets = net.targets(batch_)
    model.train()

    def bare() -> None:
        terms = net.loss_terms(batch_, targets, StepInfo(0, 1000, False))
        optimiser.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimiser.step()

    result["bare_s"] = _median_step(bare, steps)
    if shapes and size != "cpu":  # the grid PPN's decoders
        result["shapes"] = {f"{w}x{h}": _network_step(model, batch, h, w, steps, channels_last) for w, h in
                            ((320, 320), (320, 256))}  # fmt: skip
    return result


def _network_step(model, batch: int, height: int, width: int, steps: int, channels_last: bool) -> float:
    """Median seconds of encoder + decoders + a squared-output loss + Adam at a (height, width) input."""
    import torch

    x = torch.rand(batch, 3, height, width)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    optimiser = torch.optim.Adam(model.parameters(), 1e-4)
    heads = (model.rotation, model.translation, model.confidence)

    def step() -> None:
        features = model.encoder(x)
        loss = sum(head(features).square().mean() for head in heads)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    return _median_step(step, steps)


def _render(folder: Path) -> Path:
    from dataclasses import replace

    from synthgen.dataset.pipeline import run_render
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.overrides import with_overrides

    config = with_overrides(load_scene_config(REPO / "scenes" / "dice.yaml"), images=16, shard_size=8)
    config = replace(config, render=replace(config.render, renderer="mitsuba"))
    run_render(config, str(folder), workers=2, progress=False)
    return folder


def _run_variant(data: str, args: argparse.Namespace, threads: int, policy: str, cl: bool, shapes: bool) -> dict:
    env = {**os.environ, "OMP_WAIT_POLICY": policy, "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "bench.train_step", "--child", "--data", data, "--steps", str(args.steps),
               "--batch", str(args.batch), "--threads", str(threads), "--size", args.size]  # fmt: skip
    command += (["--channels-last"] if cl else []) + (["--shapes"] if shapes else [])
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"variant threads={threads} {policy} channels_last={cl} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="a dataset folder with a train split (default: render 16 dice images)")
    parser.add_argument("--steps", type=int, default=16, help="timed steps per variant")
    parser.add_argument("--batch", type=int, default=8, help="images per step (the demo's 8)")
    parser.add_argument("--size", choices=("cpu", "tiny"), default="cpu",
                        help="the PPN: cpu (two-stage, the CPU default) or tiny (the grid PPN)")  # fmt: skip
    parser.add_argument("--out", help="also write the table into this markdown file (BENCHMARKS.md)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--threads", type=int, default=2, help=argparse.SUPPRESS)
    parser.add_argument("--channels-last", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--shapes", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.data, args.steps, args.batch, args.threads, args.channels_last, args.shapes,
                               args.size)))  # fmt: skip
        return
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or str(_render(Path(tmp) / "dice"))
        rows = []
        for threads, policy, cl in VARIANTS:
            shapes = (threads, policy) == (2, "PASSIVE")
            rows.append(((threads, policy, cl), _run_variant(data, args, threads, policy, cl, shapes)))
            print(rows[-1], file=sys.stderr)
    print("\n".join(_report(rows, args)))
    if args.out:
        from bench.report import machine_description, update_section

        update_section(args.out, HEADINGS[args.size], "\n".join(_report(rows, args, machine_description())) + "\n")


HEADINGS = {
    "tiny": "## Training step: the loop against a bare step (bench/train_step.py)",
    "cpu": "## Training step of the two-stage PPN (--size cpu): the loop against a bare step (bench/train_step.py)",
}


def _report(rows: list, args: argparse.Namespace, machine: str | None = None) -> list[str]:
    import torch

    lines = [HEADINGS[args.size], ""]
    if machine is not None:
        cmd = "python -m bench.train_step" + (f" --data {args.data}" if args.data else "") + f" --size {args.size}"
        cmd += f" --steps {args.steps}"
        lines += [f"Machine: {machine}, no GPU; torch {torch.__version__}; {time.strftime('%Y-%m-%d')}; `{cmd} "
                  f"--batch {args.batch}`; Python {platform.python_version()}. PPN --size {args.size}, 320x320 "
                  f"input, batch {args.batch}, 1 DataLoader worker; medians of {args.steps} steps after a "
                  "warm-up.", ""]  # fmt: skip
    lines += [
        "| threads | OpenMP wait | channels_last | loop s/step (median) | loop s/step (mean) | data wait | "
        "bare step s | loop / bare |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (threads, policy, cl), r in rows:
        loop = r.get("loop")
        if loop is None:
            cells = ["-", "-", "-", f"{r['bare_s']:.3f}", "-"]
        else:
            med = loop["seconds_per_step_median"]
            cells = [f"{med:.3f}", f"{loop['seconds_per_step_mean']:.3f}", f"{100 * loop['data_wait_share']:.1f}%",
                     f"{r['bare_s']:.3f}", f"{med / r['bare_s']:.2f}"]  # fmt: skip
        lines.append(f"| {threads} | {policy.lower()} | {'on' if cl else 'off'} | " + " | ".join(cells) + " |")
    shape_rows = [(k, r["shapes"]) for k, r in rows if "shapes" in r]
    if shape_rows:
        lines += ["", "Network alone (encoder + decoders + Adam), 2 threads, passive waiting, s/step:", "",
                  "| channels_last | 320x320 | 320x256 (padded 4:3) | ratio |", "|---|---|---|---|"]  # fmt: skip
        for (_, _, cl), shapes in shape_rows:
            a, b = shapes["320x320"], shapes["320x256"]
            lines.append(f"| {'on' if cl else 'off'} | {a:.3f} | {b:.3f} | {b / a:.2f} |")
    return lines


if __name__ == "__main__":
    main()
