"""Crop render time per pose: the die at 64, 128, 256 px and 4 / 16 spp, Mitsuba (train.marn.crop_render).

Rows per size and spp, each the mean over the same random in-view poses (zoom windows of a 640 x 480
camera, train.marn.crop_window):

- rebuilt (baseline): CropRenderer(cache_scenes=False), the scene built again for every crop;
- cached: CropRenderer, one scene per class, only the camera and light move;
- pool xN: CropRenderPool with N workers (cached scenes), one submit of all poses, wall time / pose.

Run: python -m bench.crop_render [--poses 20] [--workers 2] [--variant llvm_ad_rgb]. Prints a
markdown table; the die's models folder is written to a temporary folder as `synthgen render` does.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from synthgen.assets.registry import load_registry
from synthgen.core.geometry import random_rotations
from synthgen.dataset.bop_io import box_corners_model, models_info_entry, write_models_folder
from train.marn.crop_render import CropRenderer, CropRenderPool, CropRequest
from train.marn.crop_window import crop_windows

SIZES = (64, 128, 256)
SPPS = (4, 16)
K_IMAGE = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
WARMUP = 2  # renders per renderer and setting before timing (JIT compilation, caches)


def _requests(models: str, obj_id: int, corners: np.ndarray, n: int, size: int) -> list[CropRequest]:
    rng = np.random.default_rng(0)
    R = np.stack([random_rotations(rng) for _ in range(n)])
    t = rng.uniform([-0.05, -0.04, 0.2], [0.05, 0.04, 0.5], (n, 3))
    win = crop_windows(torch.tensor(R), torch.tensor(t), torch.tensor(K_IMAGE), torch.tensor(corners), size)
    return [CropRequest(models, obj_id, R[k], t[k], win.K_crop[k].numpy(), size, seed=k) for k in range(n)]


def _per_pose_ms(render, requests: list[CropRequest]) -> float:
    render(requests[:WARMUP])
    start = time.perf_counter()
    render(requests)
    return (time.perf_counter() - start) / len(requests) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variant", default=None)
    args = parser.parse_args()
    registry = load_registry()
    info = registry.get("die")
    with tempfile.TemporaryDirectory() as tmp:
        models = str(write_models_folder(tmp, registry, ["die"]))
        corners = box_corners_model(models_info_entry(info))
        rows = []
        for spp in SPPS:
            rebuilt = CropRenderer(args.variant, spp, cache_scenes=False)
            cached = CropRenderer(rebuilt.variant, spp)
            with CropRenderPool(args.workers, rebuilt.variant, spp) as pool:
                for size in SIZES:
                    reqs = _requests(models, info.class_id, corners, args.poses, size)
                    rows.append(
                        (
                            size,
                            spp,
                            _per_pose_ms(rebuilt.render_many, reqs),
                            _per_pose_ms(cached.render_many, reqs),
                            _per_pose_ms(pool.render_many, reqs),
                        )
                    )
            variant = rebuilt.variant
            rebuilt.close()
            cached.close()
    print(f"crop render, die, {args.poses} poses, variant {variant}, {os.cpu_count()} CPU cores, direct integrator\n")
    print(f"| size | spp | rebuilt (baseline) ms | cached ms | pool x{args.workers} ms | cached speed-up |")
    print("|---:|---:|---:|---:|---:|---:|")
    for size, spp, base, cache, pooled in rows:
        print(f"| {size} | {spp} | {base:.1f} | {cache:.1f} | {pooled:.1f} | {base / cache:.2f}x |")


if __name__ == "__main__":
    main()
