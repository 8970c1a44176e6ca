"""Overscan benchmark: what rendering the augmented image's preimage costs (issue 25).

    .venv/bin/python -m bench.overscan [--images 8] [--repeats 2] [--scene scenes/dice.yaml]
        [--renderers blender mitsuba] [--out BENCHMARKS.md]

The same drawn SceneSpecs (the scene's seed, shard 0) are rendered by one renderer per
backend through three cameras, interleaved image by image so that load on a shared
machine hits all three alike:

- `frame`: the spec's own camera, what synthgen rendered before the overscan (the
  augmented image then shows background wherever its preimage leaves this frame);
- `window`: synthgen.finish.composite.render_camera, the render the finish stage makes
  now (the preimage's bounding box for this image's shift and rotation, in 32 px steps;
  an image-sized window for a pure shift);
- `fixed`: one margin for every image, as large as the scene's biggest shift plus the
  corners of its biggest rotation (the window of the largest rotation, widened by the
  largest shift on every side), the simpler alternative.

Timed: `renderer.render()` as a whole, seconds per image: each (image, camera) is the
fastest of `repeats` timed passes (on a shared machine the fastest is the least
disturbed), after a warm-up pass that rendered every camera of every image once
(Mitsuba compiles its kernels once per film size; the warm-up's seconds are reported
apart). The warp that follows is timed too (warp_render of the window render and of the
frame render, with the meshes), the fastest of the passes likewise.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CAMERAS = ("frame", "window", "fixed")


def cameras(spec, config):
    """{name: (CameraSpec, window)} of the three cameras for one spec (module docstring)."""
    import numpy as np

    from synthgen.core.geometry import render_window
    from synthgen.finish.composite import render_camera
    from synthgen.scene.spec import CameraSpec

    cam = spec.camera
    out = {"frame": (cam, (0, 0, cam.width, cam.height)), "window": render_camera(cam, spec.augmentation)}
    aug = config.augmentation
    shift = int(np.floor(aug.shift_px))
    # The union of the windows of the largest rotation either way (the corners' extremes at
    # up to 15 degrees), widened by the largest shift on every side.
    boxes = [render_window(cam.K_array, (cam.width, cam.height), a, (0, 0), step=1) for a in (-1, 1)
             for a in [a * aug.rotate_deg]]  # fmt: skip
    x0, y0 = min(b[0] for b in boxes) - shift, min(b[1] for b in boxes) - shift
    w = max(b[0] + b[2] for b in boxes) + shift - x0
    h = max(b[1] + b[3] for b in boxes) + shift - y0
    K = cam.K_array.copy()
    K[:2, 2] -= (x0, y0)
    out["fixed"] = (CameraSpec(w, h, tuple(float(v) for v in K.reshape(-1))), (x0, y0, cam.width, cam.height))
    return out


def measure_backend(name: str, scene: str, images: int, repeats: int) -> dict:
    from synthgen.core.memory import keep_freed_pages
    from synthgen.finish.composite import warp_render
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    keep_freed_pages()  # as synthgen render's renderer processes do
    config = load_scene_config(Path(scene))
    sampler = SceneSampler(config)
    specs = [sampler.sample(0, i) for i in range(images)]
    views = [cameras(s, config) for s in specs]
    renderer = make_renderer(name)
    best: dict[tuple[str, int], float] = {}  # (camera, image) -> fastest render call
    best_warp: dict[tuple[str, int], float] = {}
    try:
        start = time.perf_counter()
        for spec, view in zip(specs, views, strict=True):  # warm-up: every film size once
            for camera, _ in view.values():
                renderer.render(replace(spec, camera=camera))
        warm_up = time.perf_counter() - start
        for _ in range(repeats):
            for i, (spec, view) in enumerate(zip(specs, views, strict=True)):
                order = CAMERAS[i % 3 :] + CAMERAS[: i % 3]  # rotate who goes first
                for key in order:
                    camera, window = view[key]
                    t0 = time.perf_counter()
                    result = renderer.render(replace(spec, camera=camera))
                    best[key, i] = min(best.get((key, i), float("inf")), time.perf_counter() - t0)
                    if key != "fixed":
                        meshes = [
                            (o.instance_id, g.vertices, g.faces, g.closed, o.R_array, o.t_array)
                            for o, g in ((o, sampler.poses.geometries[o.class_name]) for o in spec.objects)
                        ]
                        t0 = time.perf_counter()
                        warp_render(result, spec.camera.K_array, spec.augmentation, meshes=meshes, window=window)
                        best_warp[key, i] = min(best_warp.get((key, i), float("inf")), time.perf_counter() - t0)
    finally:
        renderer.close()
    seconds = {key: sum(best[key, i] for i in range(images)) for key in CAMERAS}
    warp = {key: sum(best_warp[key, i] for i in range(images)) for key in ("frame", "window")}
    pixels = {key: sum(v[key][0].width * v[key][0].height for v in views) for key in CAMERAS}
    sizes = {key: len({(v[key][0].width, v[key][0].height) for v in views}) for key in CAMERAS}
    return {
        "backend": name,
        "s": {k: v / images for k, v in seconds.items()},
        "mpx": {k: v / images / 1e6 for k, v in pixels.items()},
        "warp_ms": {k: 1e3 * v / images for k, v in warp.items()},
        "sizes": sizes,
        "warm_up_s": warm_up,
    }


def table(rows: list[dict], header: str) -> str:
    lines = [
        header,
        "",
        "| backend | camera | s / image (render call) | vs frame | Mpx / image | film sizes | warp ms |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        for key in CAMERAS:
            warp = f"{r['warp_ms'][key]:.1f}" if key in r["warp_ms"] else ""
            lines.append(
                f"| {r['backend']} | {key} | {r['s'][key]:.3f} | {r['s'][key] / r['s']['frame'] - 1:+.1%} | "
                f"{r['mpx'][key]:.3f} | {r['sizes'][key]} | {warp} |"
            )
    lines += ["", "Warm-up (every film size rendered once): " + ", ".join(
        f"{r['backend']} {r['warm_up_s']:.1f} s" for r in rows)]  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2, help="timed passes; each image's fastest counts")
    parser.add_argument("--scene", default=str(REPO / "scenes" / "dice.yaml"))
    parser.add_argument("--renderers", nargs="+", default=["blender", "mitsuba"])
    parser.add_argument("--out", default=None, help="print only, unless a BENCHMARKS.md to update")
    args = parser.parse_args()

    from bench.report import machine_description, update_section
    from synthgen.render.factory import run_in_fresh_process

    rows = [
        run_in_fresh_process(measure_backend, n, args.scene, args.images, args.repeats, timeout=3600)
        for n in args.renderers
    ]
    heading = "## Overscan: rendering the augmented image's preimage (bench/overscan.py)"
    text = table(
        rows,
        f"{heading}\n\nMachine: {machine_description()}; {time.strftime('%Y-%m-%d')}; "
        f"`python -m bench.overscan --images {args.images} --repeats {args.repeats} --scene {Path(args.scene).name}`.",
    )
    print(text)
    if args.out:
        update_section(Path(args.out), heading, text)


if __name__ == "__main__":
    main()
