"""Render benchmark: seconds per image per backend and preset at 640x480 with 1, 3, 5
objects, the share of wall time outside the renderer's own render call, and a naive
Blender baseline measured in the same run.

    .venv/bin/python -m bench.render [--images 4] [--out BENCHMARKS.md]

Each backend runs in its own process (one renderer per process, as the pipeline's
workers do). Per image the timed work is the whole sample: render, pose-exact warp,
annotation (full silhouettes, visible masks, gt_info), background compositing and
colour augmentation. The naive baseline is bench/naive_blender.py: reset the scene,
import meshes, make materials and lights for every image, and get the masks from a
second render, as hand-written scripts and BlenderProc's segmentation pass do.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TOYS = ["giraffe_parent", "zebra_parent", "lion_parent", "elephant_parent", "tiger_parent", "rhino_parent"]


def scene_config(count: int, preset: str, renderer: str):
    from synthgen.scene.config import parse_scene_config

    return parse_scene_config(
        {
            "seed": 11,
            "camera": {"preset": "kinect_v2_color_crop"},
            "objects": {"classes": ["die", *TOYS], "count": [count, count]},
            "pose": {"z": [0.25, 1.2]},
            "augmentation": {"shift_px": 16, "rotate_deg": 10, "contrast": [0.9, 1.1]},
            "render": {"renderer": renderer, "preset": preset},
        },
        "bench.yaml",
    )


def measure_backend(renderer_name: str, presets: list[str], counts: list[int], images: int) -> list[dict]:
    from synthgen.core.memory import keep_freed_pages
    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.sampler import SceneSampler

    keep_freed_pages()  # as synthgen render's renderer processes do (synthgen.core.memory)
    renderer = make_renderer(renderer_name)
    rows = []
    try:
        for preset in presets:
            for count in counts:
                sampler = SceneSampler(scene_config(count, preset, renderer_name))
                produce_sample(sampler.sample(0, 0), renderer, sampler.backgrounds, sampler.poses.geometries)  # warm-up
                wall = call = passes = drawing = 0.0
                info = {}
                for i in range(1, images + 1):
                    # Drawn just before it is produced, as render_sample does: the annotation then
                    # finds the sampler's final silhouettes in their cache (synthgen.core.silhouette).
                    start = time.perf_counter()
                    spec = sampler.sample(0, i)
                    drawing += time.perf_counter() - start
                    start = time.perf_counter()
                    sample = produce_sample(spec, renderer, sampler.backgrounds, sampler.poses.geometries)
                    wall += time.perf_counter() - start
                    call += sample.timings["render"]  # renderer.render(), the whole call
                    passes += sample.render_info["render_seconds"]  # the backend's render passes alone
                    info = sample.render_info
                rows.append(
                    {
                        "backend": renderer_name,
                        "preset": preset,
                        "objects": count,
                        "s_per_image": wall / images,
                        "render_call_s": call / images,
                        "outside_share": 1 - call / wall,
                        "outside_passes_share": 1 - passes / wall,
                        "sampling_s": drawing / images,
                        "outside_share_with_sampling": 1 - call / (wall + drawing),
                        "variant": info.get("variant", info.get("device", "")),
                        "samples": info.get("samples"),
                    }
                )
                print(rows[-1], flush=True)
    finally:
        renderer.close()
    return rows


def measure_naive(counts: list[int], images: int) -> list[dict]:
    from bench.naive_blender import naive_render
    from synthgen.scene.sampler import SceneSampler

    rows = []
    for count in counts:
        sampler = SceneSampler(scene_config(count, "fast", "blender"))
        specs = [sampler.sample(0, i) for i in range(images + 1)]
        naive_render(specs[0])  # warm-up, as for the persistent renderer
        start = time.perf_counter()
        for spec in specs[1:]:
            naive_render(spec)
        rows.append({"backend": "naive blender", "preset": "fast", "objects": count,
                     "s_per_image": (time.perf_counter() - start) / images})  # fmt: skip
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    from bench.report import bench_command, machine_description, update_section
    from synthgen.render.factory import run_in_fresh_process

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=4, help="timed images per configuration (default 4)")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"), help="markdown file to update")
    args = parser.parse_args()
    counts = [1, 3, 5]
    rows = []
    rows += run_in_fresh_process(measure_backend, "blender", ["fast", "quality"], counts, args.images)
    rows += run_in_fresh_process(measure_backend, "mitsuba", ["fast", "quality"], counts, args.images)
    rows += run_in_fresh_process(measure_naive, counts, args.images)
    fast = {r["objects"]: r["s_per_image"] for r in rows if r["backend"] == "blender" and r["preset"] == "fast"}
    naive = {r["objects"]: r["s_per_image"] for r in rows if r["backend"] == "naive blender"}
    lines = [
        "## Rendering (bench/render.py)",
        "",
        f"Machine: {machine_description()}, no GPU; "
        f"{time.strftime('%Y-%m-%d')}; `{bench_command('bench.render')}`. 640x480, "
        f"{args.images} timed images per row after one warm-up; per image: render, warp, annotate, "
        "composite, colour augmentation. The render call is `renderer.render()` as a whole (scene update, "
        "material jitter and pass read-back included); the render passes are the backend's own render "
        "calls alone (Mitsuba's two `mi.render`, Blender's render operator).",
        "",
        "| backend | preset | objects | s / image | render call s | outside render call | outside render passes "
        "| SceneSpec draw s | outside render call, draw included | variant / device | samples |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |",
    ]

    def share(r: dict, key: str) -> str:
        return f"{100 * r[key]:.1f}%" if key in r else "-"

    for r in rows:
        call = f"{r['render_call_s']:.3f}" if "render_call_s" in r else "-"
        draw = f"{r['sampling_s']:.3f}" if "sampling_s" in r else "-"
        lines.append(
            f"| {r['backend']} | {r['preset']} | {r['objects']} | {r['s_per_image']:.3f} | {call} | "
            f"{share(r, 'outside_share')} | {share(r, 'outside_passes_share')} | {draw} | "
            f"{share(r, 'outside_share_with_sampling')} | {r.get('variant', '')} | {r.get('samples', '') or ''} |"
        )
    lines += ["", "Naive baseline / persistent Blender (fast), same specs, same run:", ""]
    lines += [f"- {n} objects: {naive[n] / fast[n]:.2f}x ({naive[n]:.3f} s vs {fast[n]:.3f} s)" for n in counts]
    section = "\n".join(lines) + "\n"
    update_section(args.out, "## Rendering (bench/render.py)", section)
    print(section)


if __name__ == "__main__":
    main()
