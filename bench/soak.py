"""Soak: memory over thousands of renders with one persistent renderer per backend.

    .venv/bin/python bench/soak.py [--renderers blender mitsuba] [--images 2000] [--out BENCHMARKS.md]

Each backend runs in its own process (one renderer per process, as the pipeline's
workers do) and renders `--images` tiny images (64x48, 1 spp) alternating 1-5 dice and
1-3 animal toys, so pools grow, shrink and swap, with the full per-sample path
(render, warp, annotation, compositing). The resident set size is read every 100
images, with where it is (synthgen.core.memory.heap_usage: glibc's heap in use, free
space inside the heap, and everything outside the heap). A renderer that levels off has
a flat second half: the report gives the growth over the whole run and over its second
half, and draws the curves (bench/results/soak_memory.png). `--blender-default-heap`
adds a Blender run with glibc's default allocator settings (without
synthgen.core.memory.steady_heap), for the comparison.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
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


def soak(renderer_name: str, images: int, every: int = 100, default_heap: bool = False) -> dict:
    """Render `images` samples with one renderer; memory every `every` images."""
    import gc

    if default_heap:  # the renderer's steady_heap call becomes a no-op
        import synthgen.render.blender as blender_backend

        blender_backend.steady_heap = lambda: False
    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import parse_scene_config
    from synthgen.scene.sampler import SceneSampler

    camera = {"width": 64, "height": 48, "K": [80.0, 80.0, 31.5, 23.5]}
    render = {"renderer": renderer_name, "samples": 1}
    samplers = [
        SceneSampler(parse_scene_config({"camera": camera, "objects": {"classes": ["die"], "count": [1, 5]},
                                         "pose": {"z": [0.05, 0.2]}, "render": render}, "dice.yaml")),
        SceneSampler(parse_scene_config({"camera": camera, "objects": {"classes": ["zebra_parent", "lion_child",
                                         "rhino_parent"], "count": [1, 3]}, "pose": {"z": [0.4, 1.5]},
                                         "render": render}, "toys.yaml")),
    ]  # fmt: skip
    renderer = make_renderer(renderer_name)
    label = f"{renderer_name} (glibc defaults)" if default_heap else renderer_name
    readings = [(0, rss_mb())]
    details = []
    start = time.time()
    for i in range(images):
        sampler = samplers[i % 2]
        produce_sample(sampler.sample(0, i), renderer, sampler.backgrounds, sampler.poses.geometries)
        if (i + 1) % every == 0:
            gc.collect()
            details.append(_reading(i + 1))
            readings.append((i + 1, details[-1]["rss_mb"]))
            d = details[-1]
            print(f"{label}: {i + 1:>6} images  RSS {d['rss_mb']:.1f} MB  heap in use {d.get('in_use_mb', 0):.1f} "
                  f"free {d.get('free_mb', 0):.1f}  outside heap {d['outside_heap_mb']:.1f}", flush=True)  # fmt: skip
    renderer.close()
    return {"renderer": label, "images": images, "seconds": time.time() - start, "readings": readings,
            "details": details}  # fmt: skip


COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44))


def _picture(results: list[dict], path: Path, size: tuple[int, int] = (760, 380)) -> None:
    """RSS against images rendered, one line per backend, drawn with Pillow."""
    from PIL import Image, ImageDraw

    from synthgen.core.fonts import load_font

    font = load_font(13)
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    left, top, right, bottom = 70, 30, size[0] - 20, size[1] - 45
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
    draw.text((left, 8), "Resident set size, one persistent renderer (64x48, dice and toys)", fill="black", font=font)
    for i, r in enumerate(results):
        colour = COLOURS[i % len(COLOURS)]
        line = [xy(n, mb) for n, mb in r["readings"][1:]]
        draw.line(line, fill=colour, width=2)
        draw.text((right - 150, top + 8 + 18 * i), f"{r['renderer']} ({r['seconds']:.0f} s)", fill=colour, font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def main() -> None:
    from bench.report import update_section
    from synthgen.render.factory import run_in_fresh_process

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--renderers", nargs="+", default=["blender", "mitsuba"], choices=["blender", "mitsuba"])
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--blender-default-heap", action="store_true",
                        help="also run Blender without synthgen.core.memory.steady_heap")  # fmt: skip
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    runs = [(name, False) for name in args.renderers]
    if args.blender_default_heap:
        runs.insert(0, ("blender", True))
    results = [run_in_fresh_process(soak, name, args.images, 100, default) for name, default in runs]
    _picture(results, PICTURE)
    heading = "## Soak: memory over thousands of renders (bench/soak.py)"
    lines = [
        heading,
        "",
        f"`{' '.join([Path(sys.executable).name, *sys.argv])}`, {time.strftime('%Y-%m-%d')}: one persistent "
        f"renderer per backend, {args.images} samples each (64x48, 1 spp, 1-5 dice and 1-3 toys alternating; "
        "render, warp, annotation, compositing). RSS in MB; the second half is images "
        f"{args.images // 2}-{args.images}.",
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
    lines += ["", f"![RSS over the soak]({PICTURE.relative_to(REPO)})", ""]
    for r in results:
        lines.append(f"{r['renderer']}: " + " ".join(f"{n}: {mb:.0f}" for n, mb in r["readings"][1:]) + " (images: MB)")
        lines.append("")
    section = "\n".join(lines)
    update_section(args.out, heading, section)
    print(section)


if __name__ == "__main__":
    main()
