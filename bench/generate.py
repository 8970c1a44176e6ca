"""Dataset generation benchmark: images/s of `synthgen render` with 1 and 2 worker
processes (scaling efficiency), and what annotation and shard writing cost per image
as a share of the render time.

    .venv/bin/python bench/generate.py [--images 24] [--renderer blender] [--out BENCHMARKS.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    from bench.report import update_section
    from synthgen.dataset.pipeline import run_render
    from synthgen.dataset.shards import ShardWriter, sample_members
    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--renderer", default="blender", choices=["blender", "mitsuba"])
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    base = load_scene_config(REPO / "scenes" / "dice.yaml")
    config = replace(
        base,
        output=replace(base.output, images=args.images, shard_size=max(1, args.images // 4), splits=()),
        render=replace(base.render, renderer=args.renderer),
    )
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            start = time.perf_counter()
            run_render(config, Path(tmp) / f"w{workers}", workers=workers, progress=False)
            rates[workers] = args.images / (time.perf_counter() - start)
            print(f"{workers} worker(s): {rates[workers]:.2f} images/s", flush=True)
        # Per-stage costs in one process: render vs annotation vs shard writing.
        sampler = SceneSampler(config)
        renderer = make_renderer(args.renderer)
        totals = {"render": 0.0, "warp": 0.0, "annotate": 0.0, "finish": 0.0, "write": 0.0}
        n = min(args.images, 12)
        with ShardWriter(Path(tmp) / "timing.tar") as writer:
            for i in range(n + 1):
                sample = produce_sample(sampler.sample(99, i), renderer, sampler.backgrounds, sampler.poses.geometries)
                start = time.perf_counter()
                writer.add(f"{99:06d}_{i:06d}", sample_members(f"{99:06d}_{i:06d}", sample))
                write = time.perf_counter() - start
                if i == 0:
                    continue  # warm-up
                for k, v in sample.timings.items():
                    totals[k] += v
                totals["write"] += write
            writer.close()
        renderer.close()
    per = {k: v / n for k, v in totals.items()}
    share = (per["annotate"] + per["write"]) / per["render"]
    section = "\n".join(
        [
            "## Generation (bench/generate.py)",
            "",
            f"Machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; {time.strftime('%Y-%m-%d')}; "
            f"`python bench/generate.py --images {args.images} --renderer {args.renderer}`; scenes/dice.yaml "
            f"(640x480, 1-5 dice, fast preset), {config.output.shard_size} images per shard.",
            "",
            "| workers | images/s | scaling efficiency |",
            "| ---: | ---: | ---: |",
            f"| 1 | {rates[1]:.2f} | 100% |",
            f"| 2 | {rates[2]:.2f} | {100 * rates[2] / (2 * rates[1]):.0f}% |",
            "",
            f"Per image, one process, {n} images: render {per['render']:.3f} s, warp {per['warp']:.3f} s, "
            f"annotate {per['annotate']:.3f} s, composite + colour {per['finish']:.3f} s, shard write "
            f"{per['write']:.3f} s. Annotation + writing = {100 * share:.1f}% of the render time (target <= 5%).",
            "",
        ]
    )
    update_section(args.out, "## Generation (bench/generate.py)", section)
    print(section)


if __name__ == "__main__":
    main()
