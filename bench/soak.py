"""Soak: memory over thousands of renders with one persistent renderer per backend.

    .venv/bin/python -m bench.soak [--renderers blender mitsuba] [--images 2000] [--out BENCHMARKS.md]
    .venv/bin/python -m bench.soak --vary counts classes [--images 2000]     (or --isolate: all variations)
    .venv/bin/python -m bench.soak --sampler-only 3000

Each backend runs in its own process (one renderer per process, as the pipeline's
workers do) and renders `--images` tiny images (64x48, 1 spp) alternating 1-5 dice and
1-3 animal toys, so pools grow, shrink and swap, with the full per-sample path
(render, warp, annotation, compositing). The resident set size is read every 100
images, with where it is (synthgen.core.memory.heap_usage: glibc's heap in use, free
space inside the heap, and everything outside the heap). A renderer that levels off has
a flat second half: the report gives the growth over the whole run and over its second
half, and draws the curves (bench/results/soak_memory.png).

`--vary` runs Blender's render call alone, one run per variation: a fixed 3-dice scene
changed in nothing, its material values only or its poses only ("same", "materials",
"poses"); the dice sampler's 1-5 dice as drawn ("counts"); a 2-dice and a 2-toy scene taking
turns ("classes"). `--isolate` runs them all. They tell which change of scene the growth
follows (section and picture of their own: bench/results/soak_variations.png).
`--sampler-only N` draws N scenes with no renderer: the sampler's own memory.
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PICTURE = REPO / "bench" / "results" / "soak_memory.png"


def rss_mb() -> float:
    """This process's resident set size, MB (/proc/self/status VmRSS)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def _reading(images: int) -> dict:
    from synthgen.core.memory import heap_usage

    rss = rss_mb()
    heap = heap_usage() or {}
    outside = rss - heap["heap_mb"] - heap["mmapped_mb"] if heap else float("nan")
    return {"images": images, "rss_mb": rss, **heap, "outside_heap_mb": outside}


VARIATIONS = {
    "full": "full path, dice and toys alternating",
    "same": "render only, the same scene",
    "materials": "render only, new material values",
    "poses": "render only, new poses",
    "counts": "render only, 1-5 dice as drawn",
    "classes": "render only, a 2-dice and a 2-toy scene alternating",
}


def _samplers(renderer_name: str) -> list:
    from synthgen.scene.config import parse_scene_config
    from synthgen.scene.sampler import SceneSampler

    camera = {"width": 64, "height": 48, "K": [80.0, 80.0, 31.5, 23.5]}
    render = {"renderer": renderer_name, "samples": 1}
    return [
        SceneSampler(parse_scene_config({"camera": camera, "objects": {"classes": ["die"], "count": [1, 5]},
                                         "pose": {"z": [0.05, 0.2]}, "render": render}, "dice.yaml")),
        SceneSampler(parse_scene_config({"camera": camera, "objects": {"classes": ["zebra_parent", "lion_child",
                                         "rhino_parent"], "count": [1, 3]}, "pose": {"z": [0.4, 1.5]},
                                         "render": render}, "toys.yaml")),
    ]  # fmt: skip


def _first_with(sampler, shard: int, count: int):
    """The first scene of `shard` (index 0, 1, ...) that holds `count` objects."""
    return next(s for k in range(100) if len((s := sampler.sample(shard, k)).objects) == count)


def _varied_specs(samplers: list, images: int, vary: str):
    """The specs of a render-only run: one 3-dice scene changed in `vary` only ("same",
    "materials", "poses"); the dice sampler's scenes as drawn ("counts"); or two fixed
    scenes of other meshes, 2 dice and 2 toys, taking turns ("classes")."""
    from dataclasses import replace

    import numpy as np

    sampler = samplers[0]
    if vary == "counts":
        yield from (sampler.sample(1 + i, 0) for i in range(images))
        return
    if vary == "classes":
        pair = [_first_with(smp, 0, 2) for smp in samplers]
        yield from (pair[i % 2] for i in range(images))
        return
    base = _first_with(sampler, 0, 3)
    for i in range(images):
        if vary == "same":
            yield base
        elif vary == "materials":
            rng = np.random.default_rng(i)
            yield replace(base, objects=tuple(
                replace(o, material=replace(o.material, hue_shift=float(rng.uniform(-0.02, 0.02)),
                                            roughness=float(rng.uniform(0.2, 0.8))))
                for o in base.objects))  # fmt: skip
        else:  # poses: those of a fresh 3-dice draw, objects and materials unchanged
            other = _first_with(sampler, 1 + i, 3)
            yield replace(
                base, objects=tuple(replace(o, R=p.R, t=p.t) for o, p in zip(base.objects, other.objects, strict=True))
            )


def soak(renderer_name: str, images: int, every: int = 100, vary: str = "full") -> dict:
    """Render `images` samples with one renderer; memory every `every` images."""
    import gc

    from synthgen.core.memory import keep_freed_pages
    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer

    keep_freed_pages()  # as synthgen render's renderer processes (synthgen.core.memory)
    samplers = _samplers(renderer_name)
    renderer = make_renderer(renderer_name)
    label = renderer_name if vary == "full" else f"{renderer_name}, {VARIATIONS[vary]}"
    rss_at_start = rss_mb()
    details = []
    start = time.time()
    varied = None if vary == "full" else _varied_specs(samplers, images, vary)
    for i in range(images):
        if varied is None:
            sampler = samplers[i % 2]
            produce_sample(sampler.sample(0, i), renderer, sampler.backgrounds, sampler.poses.geometries)
        else:
            renderer.render(next(varied))
        if (i + 1) % every == 0:
            gc.collect()
            details.append(d := _reading(i + 1))
            print(f"{label}: {i + 1:>6} images  RSS {d['rss_mb']:.1f} MB  heap in use {d.get('in_use_mb', 0):.2f} "
                  f"free {d.get('free_mb', 0):.1f}  outside heap {d['outside_heap_mb']:.1f}", flush=True)  # fmt: skip
    renderer.close()
    readings = [(0, rss_at_start)] + [(d["images"], d["rss_mb"]) for d in details]
    return {"renderer": label, "images": images, "seconds": time.time() - start, "readings": readings,
            "details": details}  # fmt: skip


def sampler_soak(samples: int, every: int = 250) -> list[dict]:
    """Draw `samples` scenes of the soak's dice sampler (1-5 dice, as drawn) with no renderer; memory every `every`."""
    import gc

    sampler = _samplers("blender")[0]
    details = []
    for i in range(samples):
        sampler.sample(1 + i, 0)
        if (i + 1) % every == 0:
            gc.collect()
            details.append(_reading(i + 1))
            print(f"sampler: {i + 1:>6} scenes  heap in use {details[-1].get('in_use_mb', 0):.3f} MB", flush=True)
    return details


def _sampler_section(samples: int, out: str) -> None:
    from bench.report import bench_command, update_section

    details = sampler_soak(samples)
    heading = "## Soak: the scene sampler alone (bench/soak.py --sampler-only)"
    steps = " ".join(f"{b['images']}: {b['in_use_mb'] - a['in_use_mb']:+.3f}" for a, b in itertools.pairwise(details))
    lines = [
        heading,
        "",
        f"`{bench_command('bench.soak')}`, {time.strftime('%Y-%m-%d')}: the dice sampler of "
        f"the soak draws {samples} scenes (poses, collision tests, min_in_view silhouettes), no renderer. glibc's "
        f"heap in use, MB: {details[0]['in_use_mb']:.3f} after {details[0]['images']} scenes, "
        f"{details[-1]['in_use_mb']:.3f} after {details[-1]['images']}; RSS {details[0]['rss_mb']:.1f} -> "
        f"{details[-1]['rss_mb']:.1f} MB; outside the heap {details[0]['outside_heap_mb']:.1f} -> "
        f"{details[-1]['outside_heap_mb']:.1f} MB.",
        "",
        f"Growth of the heap in use per {details[1]['images'] - details[0]['images']} scenes (scenes: MB): {steps}",
        "",
    ]
    section = "\n".join(lines)
    update_section(out, heading, section)
    print(section)


COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (140, 86, 75))


def _picture(results: list[dict], path: Path, size: tuple[int, int] = (900, 400)) -> None:
    """RSS against images rendered, one line per backend, drawn with Pillow."""
    from PIL import Image, ImageDraw

    from synthgen.core.fonts import load_font

    font = load_font(13)
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    # The legend goes above the plot, one line per run, so it never lies over a curve.
    left, top, right, bottom = 70, 34 + 18 * len(results), size[0] - 20, size[1] - 45
    points = [(n, mb) for r in results for n, mb in r["readings"][1:]]
    n_max = max(n for n, _ in points)
    lo, hi = min(mb for _, mb in points), max(mb for _, mb in points)
    pad = max(5.0, 0.1 * (hi - lo))
    lo, hi = lo - pad, hi + pad

    def xy(n: float, mb: float) -> tuple[float, float]:
        return left + (right - left) * n / n_max, bottom - (bottom - top) * (mb - lo) / (hi - lo)

    draw.rectangle([left, top, right, bottom], outline=(120, 120, 120))
    for k in range(5):
        mb = lo + (hi - lo) * k / 4
        y = xy(0, mb)[1]
        draw.line([left, y, right, y], fill=(230, 230, 230))
        draw.text((5, y - 7), f"{mb:.0f} MB", fill="black", font=font)
    for k in range(5):
        n = n_max * k / 4
        x = xy(n, lo)[0]
        draw.text((x - 15, bottom + 6), f"{n:.0f}", fill="black", font=font)
    draw.text(((left + right) / 2 - 50, bottom + 24), "images rendered", fill="black", font=font)
    draw.text((left, 8), "Resident set size, one persistent renderer (64x48)", fill="black", font=font)
    for i, r in enumerate(results):
        colour = COLOURS[i % len(COLOURS)]
        line = [xy(n, mb) for n, mb in r["readings"][1:]]
        draw.line(line, fill=colour, width=2)
        draw.text((left + 10, 28 + 18 * i), f"{r['renderer']} ({r['seconds']:.0f} s)", fill=colour, font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def main() -> None:
    from bench.report import bench_command, update_section
    from synthgen.render.factory import run_in_fresh_process

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--renderers", nargs="*", default=None, choices=["blender", "mitsuba"],
                        help="full-path soaks (default: both, unless --vary or --isolate alone is given)")  # fmt: skip
    parser.add_argument("--images", type=int, default=2000)
    isolate_help = (
        "also run Blender's render call alone: one scene varied in nothing, its materials or its poses; "
        "1-5 dice as drawn; two scenes of other meshes taking turns"
    )
    parser.add_argument("--isolate", action="store_true", help=isolate_help)
    parser.add_argument("--vary", nargs="+", default=[], choices=[v for v in VARIATIONS if v != "full"],
                        help="Blender render-only runs of these variations (--isolate: all)")  # fmt: skip
    parser.add_argument("--sampler-only", type=int, metavar="SCENES", default=0,
                        help="instead: draw SCENES scenes with no renderer (the sampler's own memory)")  # fmt: skip
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    if args.sampler_only:
        _sampler_section(args.sampler_only, args.out)
        return
    variations = [v for v in VARIATIONS if v != "full"] if args.isolate else args.vary
    renderers = args.renderers if args.renderers is not None else ([] if variations else ["blender", "mitsuba"])
    runs = [(name, "full") for name in renderers] + [("blender", vary) for vary in variations]
    results = [run_in_fresh_process(soak, name, args.images, 100, vary) for name, vary in runs]
    if renderers:
        picture, heading = PICTURE, "## Soak: memory over thousands of renders (bench/soak.py)"
    else:
        picture = PICTURE.with_name("soak_variations.png")
        heading = "## Soak: what Blender's growth follows (bench/soak.py --vary)"
    _picture(results, picture)
    what = (
        f"one persistent renderer per backend, {args.images} samples each (64x48, 1 spp, 1-5 dice and 1-3 toys "
        "alternating; render, warp, annotation, compositing)"
        if renderers
        else f"one persistent Blender renderer per row, {args.images} renders of the render call alone (64x48, 1 spp)"
    )
    if variations:
        what += "; render-only rows: " + "; ".join(VARIATIONS[v].removeprefix("render only, ") for v in variations)
    lines = [
        heading,
        "",
        f"`{bench_command('bench.soak')}`, {time.strftime('%Y-%m-%d')}: {what}. RSS in MB; "
        "the heap columns are glibc's (synthgen.core.memory.heap_usage), 'outside the heap' is the rest of the "
        f"RSS; the second half is images {args.images // 2}-{args.images}.",
        "",
        "| renderer | after 100 | after half | at the end | growth, whole run | growth, second half "
        "| second half: heap in use | heap free | outside the heap | s |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        rss = dict(r["readings"])
        first, half, last = rss[100], rss[(args.images // 2) // 100 * 100], rss[args.images // 100 * 100]
        by_n = {d["images"]: d for d in r["details"]}
        h0, h1 = by_n[(args.images // 2) // 100 * 100], by_n[args.images // 100 * 100]
        growth = {k: h1.get(k, float("nan")) - h0.get(k, float("nan")) for k in ("in_use_mb", "free_mb",
                                                                                   "outside_heap_mb")}  # fmt: skip
        lines.append(f"| {r['renderer']} | {first:.1f} | {half:.1f} | {last:.1f} | {last - first:+.1f} "
                     f"| {last - half:+.1f} | {growth['in_use_mb']:+.1f} | {growth['free_mb']:+.1f} "
                     f"| {growth['outside_heap_mb']:+.1f} | {r['seconds']:.0f} |")  # fmt: skip
    lines += ["", f"![RSS over the soak]({picture.relative_to(REPO)})", ""]
    for r in results:
        series = " ".join(
            f"{d['images']}: {d['rss_mb']:.0f}/{d.get('in_use_mb', float('nan')):.2f}" for d in r["details"]
        )
        lines += [f"{r['renderer']} (images: RSS / heap in use, MB): {series}", ""]
    section = "\n".join(lines)
    update_section(args.out, heading, section)
    print(section)


if __name__ == "__main__":
    main()
