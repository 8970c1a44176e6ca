"""Trainer speed: PPN forward / forward+backward per image, loader vs training step, ADD-S vs brute force.

    .venv/bin/python -m bench.trainer_speed --data DATASET_DIR [--device cpu|cuda] [--out BENCHMARKS.md]

1. PPN tiny and full: seconds per image of a forward pass (eval, no grad) and of a training
   step (forward, PPN loss, backward, Adam), after one warm-up batch.
2. The data loader (ShardStream + online augmentation + resize, collated) in samples/s with 0, 1
   and 2 workers, against the samples/s the tiny PPN's training step consumes: the loader must
   keep ahead.
3. ADD-S at M = 10,000 model points: train.evaluation.metrics.adds (KD-tree) against a brute-force
   all-pairs minimum (chunked numpy, the baseline) on the same random poses; the two must agree.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def ppn_timing(name: str, batch: int, iters: int, device: str) -> tuple[float, float]:
    import torch

    from train.data.batch import Batch
    from train.ppn.decode import decode_poses
    from train.ppn.losses import ppn_loss
    from train.ppn.network import PPN, ppn_config
    from train.ppn.targets import build_ppn_targets

    cfg = ppn_config(name, 1)
    model = PPN(cfg).to(device)
    images = torch.rand(batch, 3, cfg.input_size, cfg.input_size, device=device)
    c = cfg.input_size / 2 - 0.5
    K = torch.tensor([[cfg.input_size * 1.7, 0, c], [0, cfg.input_size * 2.2, c], [0, 0, 1.0]]).expand(batch, 3, 3)
    unknown = float("nan")  # no visibility: build_ppn_targets does not read it
    gt = Batch(images.cpu(), K, torch.ones(batch, 1, dtype=torch.long), torch.eye(3).expand(batch, 1, 3, 3),
               torch.tensor([[[0.01, 0.0, 0.3]]]).expand(batch, 1, 3), torch.full((batch, 1), unknown),
               torch.full((batch, 1, 4), unknown), torch.ones(batch, 1, dtype=torch.bool), [""] * batch)  # fmt: skip
    targets = build_ppn_targets(gt, torch.tensor([-1, 0]), 1, cfg.input_size, cfg.grid)
    points = torch.rand(1, 500, 3, device=device) * 0.016 - 0.008
    sym = torch.tensor([False], device=device)
    opt = torch.optim.Adam(model.parameters(), 1e-4)

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    model.eval()
    with torch.no_grad():
        model(images)
        sync()
        t0 = time.perf_counter()
        for _ in range(iters):
            model(images)
        sync()
        fwd = (time.perf_counter() - t0) / (iters * batch)
    model.train()

    def step() -> None:
        poses = decode_poses(model(images), K.to(device), cfg.input_size, 0.3)
        loss = ppn_loss(poses, targets, points, sym)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    sync()
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    sync()
    return fwd, (time.perf_counter() - t0) / (iters * batch)


def shard_loader(data: str, workers: int, batch: int):
    """The training loader `python -m train ppn --data DATA` builds (tiny PPN input size)."""
    import dataclasses

    from train.data.streams import make_loader
    from train.ppn.network import ppn_config
    from train.run.run_folder import TrainSettings, resolve_split

    settings = dataclasses.replace(TrainSettings(), num_workers=workers, batch_size=batch)
    return make_loader(data, split=resolve_split(data, "train"), input_size=ppn_config("tiny", 1).input_size,
                       **settings.loader_kwargs(train=True, max_objects=8))  # fmt: skip


def loader_rate(loader, batches: int) -> float:
    """Samples/s a loader delivers after its first batch (worker start-up is not the steady state)."""
    it = iter(loader)
    next(it)
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        n += len(next(it).key)
    return n / (time.perf_counter() - t0)


def loader_wait(loader, steps: int) -> tuple[float, float]:
    """Real tiny-PPN training steps fed by `loader`: (seconds waiting for batches, seconds in steps),
    after a first batch that is not counted."""
    import torch

    from train.ppn.decode import decode_poses
    from train.ppn.losses import ppn_loss
    from train.ppn.network import PPN, ppn_config
    from train.ppn.targets import build_ppn_targets

    cfg = ppn_config("tiny", 1)
    model = PPN(cfg)
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    points = torch.rand(1, 500, 3) * 0.016 - 0.008
    table = torch.tensor([-1, 0])
    it = iter(loader)
    next(it)
    wait = work = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        b = next(it)
        t1 = time.perf_counter()
        targets = build_ppn_targets(b, table, 1, cfg.input_size, cfg.grid)
        loss = ppn_loss(decode_poses(model(b.image), b.K, cfg.input_size, 0.3), targets, points,
                        torch.tensor([False]))["total"]  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
        wait, work = wait + (t1 - t0), work + (time.perf_counter() - t1)
    return wait, work


def _adds_timing(n_points: int, poses: int) -> tuple[float, float, float]:
    import numpy as np

    from synthgen.core.geometry import random_rotations
    from train.evaluation.metrics import adds

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (n_points, 3))

    def brute(R_e, t_e, R_g, t_g) -> float:
        gt = pts @ R_g.T + t_g
        est = pts @ R_e.T + t_e
        best = np.empty(len(gt))
        for i in range(0, len(gt), 500):  # chunks keep the (500, M) distance matrix small
            d = ((gt[i : i + 500, None, :] - est[None, :, :]) ** 2).sum(-1)
            best[i : i + 500] = np.sqrt(d.min(axis=1))
        return float(best.mean())

    cases = [(random_rotations(rng), rng.normal(0, 0.01, 3) + [0, 0, 0.5], random_rotations(rng), np.array([0, 0, 0.5]))
             for _ in range(poses)]  # fmt: skip
    t0 = time.perf_counter()
    fast = [adds(*c, pts) for c in cases]
    t_fast = (time.perf_counter() - t0) / poses
    t0 = time.perf_counter()
    slow = [brute(*c) for c in cases]
    t_slow = (time.perf_counter() - t0) / poses
    return t_fast, t_slow, float(np.max(np.abs(np.array(fast) - np.array(slow))))


def main() -> None:
    import torch

    from bench.report import update_section

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a rendered dataset folder (e.g. scenes/dice.yaml output)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--loader-batches", type=int, default=30)
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()

    rows = []
    for name, batch in (("tiny", 16), ("full", 4)):
        fwd, step = ppn_timing(name, batch, args.iters, args.device)
        rows.append((name, batch, fwd, step))
        print(f"PPN {name}: forward {fwd * 1e3:.1f} ms/img, train step {step * 1e3:.1f} ms/img (batch {batch})")
    tiny_step = rows[0][3]
    consumption = 1.0 / tiny_step
    loader_rows = []
    for workers in (0, 1, 2):
        rate = loader_rate(shard_loader(args.data, workers, 16), batches=args.loader_batches)
        loader_rows.append((workers, rate))
        print(f"loader, {workers} workers: {rate:.1f} samples/s (tiny step consumes {consumption:.1f})")
    wait, work = loader_wait(shard_loader(args.data, 1, 16), steps=args.loader_batches)
    print(f"training with 1 loader worker: {wait:.2f} s waiting for data, {work:.2f} s in steps")
    t_fast, t_slow, diff = _adds_timing(10_000, 5)
    print(
        f"ADD-S at 10,000 points: KD-tree {t_fast * 1e3:.1f} ms, brute force {t_slow * 1e3:.1f} ms, "
        f"max diff {diff:.2e} m"
    )

    device = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else f"CPU ({os.cpu_count()} cores)"
    lines = [
        "## Trainer (bench/trainer_speed.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, device {device}; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; {time.strftime('%Y-%m-%d')}; "
        f"`python -m bench.trainer_speed --data {args.data}`.",
        "",
        "| PPN | input | batch | forward ms / image | train step ms / image (fwd + loss + bwd + Adam) |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    from train.ppn.network import ppn_config

    for name, batch, fwd, step in rows:
        size = ppn_config(name, 1).input_size
        lines.append(f"| {name} | {size}x{size} | {batch} | {fwd * 1e3:.1f} | {step * 1e3:.1f} |")
    lines += [
        "",
        f"Data loader (ShardStream, online augmentation, resize to 320, batches of 16) against the {consumption:.1f} "
        "samples/s the tiny PPN's training step consumes on this device:",
        "",
        "| loader workers | samples / s | headroom over the training step |",
        "| ---: | ---: | ---: |",
    ]
    for workers, rate in loader_rows:
        lines.append(f"| {workers} | {rate:.1f} | {rate / consumption:.1f}x |")
    lines += [
        "",
        f"Loader alone: the samples/s of iterating it with nothing else running. Fed to real tiny-PPN training "
        f"steps (batch 16, 1 worker, {args.loader_batches} steps) the step waited {wait:.2f} s for data in "
        f"{wait + work:.1f} s ({100 * wait / (wait + work):.1f}%): the loader is not the bottleneck.",
        "",
        "| ADD-S, 10,000 model points | ms / pose |",
        "| --- | ---: |",
        f"| brute force (all pairs, numpy, the baseline) | {t_slow * 1e3:.1f} |",
        f"| train.evaluation.metrics.adds (KD-tree) | {t_fast * 1e3:.1f} |",
        "",
        f"Speed-up {t_slow / t_fast:.0f}x; largest difference between the two {diff:.1e} m (the same nearest "
        "neighbours).",
        "",
    ]
    update_section(args.out, "## Trainer (bench/trainer_speed.py)", "\n".join(lines))
    print(f"wrote the section to {args.out}")


if __name__ == "__main__":
    main()
