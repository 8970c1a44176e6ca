"""Exposure benchmark: object brightness and clipped share with the exposure model off and on.

    .venv/bin/python -m bench.exposure [--images 16] [--renderers blender mitsuba]
        [--scenes scenes/dice.yaml scenes/animal_toys.yaml] [--variant NAME=KEY:VALUE,...]

For every scene and renderer, N images are drawn from the scene (the shipped seed, shard
0) and each is rendered ONCE; the same render is then finished with every exposure
variant (default: `off`, and the scene's own exposure section as `scene`), so the rows
differ by the exposure alone. Each finished image is encoded as the scene stores it (JPEG
at its quality, or PNG) and decoded again, and measured as `synthgen stats` measures a
dataset (synthgen.finish.exposure.object_brightness per instance within mask_visib):
the median of the per-instance median max-channel values and the 90th percentile of the
per-instance clipped share (>= 250). Targets (docs/exposure.md): median 90-170, clipped
share p90 <= 5 %; real LINEMOD-Occlusion test images: 131 and 1 %.

Each renderer runs in its own process (one renderer per process). A variant is a name
and exposure fields, e.g. `--variant hard=shoulder_knee:none --variant bright=target_brightness:160`.
"""

from __future__ import annotations

import argparse
import io
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class _OnceRenderer:
    """Renders a spec once and hands the same result to every variant of its finish."""

    def __init__(self, renderer):
        self.renderer, self.key, self.result = renderer, None, None

    def render(self, spec):
        key = (spec.seed_path, spec.objects)
        if key != self.key:
            self.key, self.result = key, self.renderer.render(spec)
        return self.result


def _stored(image, fmt: str, quality: int):
    """The image as a shard stores it (encoded and decoded again)."""
    import numpy as np
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG" if fmt == "jpg" else "PNG", quality=quality)
    buf.seek(0)
    with Image.open(buf) as im:
        return np.asarray(im.convert("RGB"))


def measure(scene: str, renderer_name: str, images: int, variants: dict[str, dict]) -> list[dict]:
    """Rows {scene, renderer, exposure, brightness_median, clipped_share_p90, instances, seconds}."""
    import numpy as np

    from synthgen.finish.exposure import object_brightness
    from synthgen.finish.produce import produce_sample
    from synthgen.inspect.stats import brightness_summary
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    config = load_scene_config(REPO / scene)
    sampler = SceneSampler(config)
    renderer = _OnceRenderer(make_renderer(renderer_name))
    fmt, quality = config.output.image_format, config.output.jpeg_quality
    values = {name: ([], []) for name in variants}
    start = time.perf_counter()
    try:
        for i in range(images):
            spec = sampler.sample(0, i)
            for name, fields in variants.items():
                exposure = spec.exposure if fields is None else replace(spec.exposure, **fields)
                sample = produce_sample(
                    replace(spec, exposure=exposure), renderer, sampler.backgrounds, sampler.poses.geometries
                )
                image = _stored(sample.image, fmt, quality)
                for a in sample.annotations:
                    b, c = object_brightness(image, a.mask_visib)
                    values[name][0].append(b)
                    values[name][1].append(c)
    finally:
        renderer.renderer.close()
    seconds = time.perf_counter() - start
    rows = []
    for name, (b, c) in values.items():
        summary = brightness_summary(np.array(b), np.array(c))
        rows.append({"scene": Path(scene).stem, "renderer": renderer_name, "exposure": name, **summary,
                     "images": images, "seconds": seconds})  # fmt: skip
    return rows


def _parse_variant(text: str) -> tuple[str, dict]:
    name, _, body = text.partition("=")
    fields: dict = {"mode": "auto"}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition(":")
        fields[key] = None if value.lower() in ("none", "null") else (value if key == "mode" else float(value))
    return name, fields


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=16, help="images per scene and renderer (default 16)")
    parser.add_argument("--renderers", nargs="+", default=["blender", "mitsuba"])
    parser.add_argument("--scenes", nargs="+", default=["scenes/dice.yaml", "scenes/animal_toys.yaml"])
    parser.add_argument("--variant", action="append", default=[], help="NAME=KEY:VALUE,... (exposure fields)")
    args = parser.parse_args()

    from synthgen.render.factory import run_in_fresh_process

    variants: dict[str, dict | None] = {"off": {"mode": "off"}, "scene": None}
    variants.update(_parse_variant(v) for v in args.variant)
    rows = []
    for scene in args.scenes:
        for renderer in args.renderers:
            rows += run_in_fresh_process(measure, scene, renderer, args.images, variants)
    print("| scene | renderer | exposure | median brightness | clipped share p90 | instances | images | s/image |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['scene']} | {r['renderer']} | {r['exposure']} | {r['brightness_median']:.0f} | "
            f"{100 * r['clipped_share_p90']:.1f} % | {r['instances_measured']} | {r['images']} | "
            f"{r['seconds'] / r['images']:.1f} |"
        )


if __name__ == "__main__":
    main()
