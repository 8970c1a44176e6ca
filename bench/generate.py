"""Dataset generation benchmark: images/s of `synthgen render` with 1 and 2 worker
processes (scaling efficiency), and what annotation and shard writing cost per image
as a share of the render time.

    .venv/bin/python -m bench.generate [--images 24] [--renderers blender mitsuba] [--out BENCHMARKS.md]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _config(renderer: str, images: int):
    from synthgen.scene.config import load_scene_config

    base = load_scene_config(REPO / "scenes" / "dice.yaml")
    return replace(
        base,
        output=replace(base.output, images=images, shard_size=max(1, images // 4), splits=()),
        render=replace(base.render, renderer=renderer),
    )


def stage_costs(renderer_name: str, images: int) -> dict[str, float]:
    """Seconds per image of each stage in one process (one renderer): render vs annotation vs shard writing."""
    from synthgen.core.memory import keep_freed_pages
    from synthgen.dataset.shards import ShardWriter, sample_members
    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.sampler import SceneSampler

    keep_freed_pages()  # as synthgen render's renderer processes do (synthgen.core.memory)
    sampler = SceneSampler(_config(renderer_name, images))
    renderer = make_renderer(renderer_name)
    totals = {"render": 0.0, "warp": 0.0, "annotate": 0.0, "finish": 0.0, "write": 0.0}
    with tempfile.TemporaryDirectory() as tmp, ShardWriter(Path(tmp) / "timing.tar") as writer:
        for i in range(images + 1):
            sample = produce_sample(sampler.sample(99, i), renderer, sampler.backgrounds, sampler.poses.geometries)
            start = time.perf_counter()
            writer.add(f"{99:06d}_{i:06d}", sample_members(f"{99:06d}_{i:06d}", sample))
            write = time.perf_counter() - start
            if i == 0:
                continue  # warm-up
            for k, v in sample.timings.items():
                totals[k] += v
            totals["write"] += write
    renderer.close()
    return {k: v / images for k, v in totals.items()}


def main() -> None:
    from bench.report import bench_command, machine_description, update_section
    from synthgen.dataset.pipeline import run_render
    from synthgen.render.factory import run_in_fresh_process

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--renderers", nargs="+", default=["blender", "mitsuba"], choices=["blender", "mitsuba"])
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    rows = []
    for renderer in args.renderers:
        config = _config(renderer, args.images)
        rates = {}
        with tempfile.TemporaryDirectory() as tmp:
            for workers in (1, 2):
                start = time.perf_counter()
                run_render(config, Path(tmp) / f"w{workers}", workers=workers, progress=False)
                rates[workers] = args.images / (time.perf_counter() - start)
                print(f"{renderer}, {workers} worker(s): {rates[workers]:.2f} images/s", flush=True)
        per = run_in_fresh_process(stage_costs, renderer, min(args.images, 12))
        rows.append((renderer, rates, per, config.output.shard_size))
        print(renderer, per, flush=True)
    lines = [
        "## Generation (bench/generate.py)",
        "",
        f"Machine: {machine_description()}, no GPU; {time.strftime('%Y-%m-%d')}; "
        f"`{bench_command('bench.generate')}`; scenes/dice.yaml (640x480, 1-5 dice, fast preset), "
        f"{rows[0][3]} images per shard. `synthgen render` end to end (start-up included), then each stage per "
        "image in one process (12 images after a warm-up).",
        "",
        "| renderer | images/s, 1 worker | images/s, 2 workers | scaling | render s | warp s | annotate s "
        "| composite + colour s | shard write s | annotation + writing / render |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for renderer, rates, per, _ in rows:
        share = (per["annotate"] + per["write"]) / per["render"]
        lines.append(
            f"| {renderer} | {rates[1]:.2f} | {rates[2]:.2f} | {100 * rates[2] / (2 * rates[1]):.0f}% "
            f"| {per['render']:.3f} | {per['warp']:.3f} | {per['annotate']:.3f} | {per['finish']:.3f} "
            f"| {per['write']:.3f} | {100 * share:.1f}% |"
        )
    lines += ["", "Target for annotation + writing: <= 5% of the render time, for both backends.", ""]
    section = "\n".join(lines)
    update_section(args.out, "## Generation (bench/generate.py)", section)
    print(section)


if __name__ == "__main__":
    main()
