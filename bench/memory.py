"""Memory over many renders with one persistent renderer: resident set size every 100
images, tiny images alternating dice and toy scenes (so pools grow, shrink and swap).

    .venv/bin/python bench/memory.py [--renderer blender] [--images 2000] [--out BENCHMARKS.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def main() -> None:
    from bench.report import update_section
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import parse_scene_config
    from synthgen.scene.sampler import SceneSampler

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--renderer", default="blender", choices=["blender", "mitsuba"])
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    camera = {"width": 64, "height": 48, "K": [80.0, 80.0, 31.5, 23.5]}
    samplers = [
        SceneSampler(parse_scene_config({"camera": camera, "objects": {"classes": ["die"], "count": [1, 5]},
                                         "pose": {"z": [0.05, 0.2]}, "render": {"samples": 1}}, "dice.yaml")),
        SceneSampler(parse_scene_config({"camera": camera, "objects": {"classes": ["zebra_parent", "lion_child",
                                         "rhino_parent"], "count": [1, 3]}, "pose": {"z": [0.4, 1.5]},
                                         "render": {"samples": 1}}, "toys.yaml")),
    ]  # fmt: skip
    renderer = make_renderer(args.renderer)
    readings = []
    start = time.time()
    for i in range(args.images):
        renderer.render(samplers[i % 2].sample(0, i))
        if (i + 1) % 100 == 0:
            readings.append((i + 1, rss_mb()))
            print(f"{i + 1:>6} images  RSS {readings[-1][1]:.1f} MB", flush=True)
    renderer.close()
    first, last = readings[0][1], readings[-1][1]
    section = (
        f"## Memory over {args.images} renders ({args.renderer}, bench/memory.py)\n\n"
        f"`python bench/memory.py --renderer {args.renderer} --images {args.images}`: one persistent renderer, "
        f"64x48 images alternating 1-5 dice and 1-3 toys, {time.time() - start:.0f} s. "
        f"RSS after 100 images {first:.1f} MB, after {args.images} {last:.1f} MB "
        f"(growth {last - first:+.1f} MB).\n\n" + " ".join(f"{n}: {mb:.0f}" for n, mb in readings) + " (images: MB)\n"
    )
    update_section(args.out, f"## Memory over {args.images} renders ({args.renderer}", section)
    print(section)


if __name__ == "__main__":
    main()
