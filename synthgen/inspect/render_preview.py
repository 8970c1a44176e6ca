"""A quick look at rendered samples: each image beside its visible-instance masks, with
the full silhouette of every instance (from K, R, t) outlined on top, so a person can
see that annotations sit on the pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synthgen.core.files import write_image_atomic

__all__ = ["write_render_preview"]

_PALETTE = np.array(
    [[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180], [70, 240, 240]],
    dtype=np.uint8,
)


def _outline(mask: np.ndarray) -> np.ndarray:
    inner = mask.copy()
    inner[1:-1, 1:-1] = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    return mask & ~inner


def write_render_preview(scene: str | Path, out: str | Path, n_images: int = 4, renderer: str | None = None) -> Path:
    """Render `n_images` samples of a scene (shard 0) and write image | masks pairs as a PNG."""
    from PIL import Image, ImageDraw

    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    config = load_scene_config(scene)
    sampler = SceneSampler(config)
    backend = make_renderer(renderer or config.render.renderer)
    rows = []
    try:
        for i in range(n_images):
            sample = produce_sample(sampler.sample(0, i), backend, sampler.backgrounds, sampler.poses.geometries)
            masks = np.full_like(sample.image, 30)
            overlay = sample.image.copy()
            for k, ann in enumerate(sample.annotations):
                colour = _PALETTE[k % len(_PALETTE)]
                masks[ann.mask_visib] = colour
                overlay[_outline(ann.mask)] = colour
            rows.append((np.concatenate([overlay, masks], axis=1), sample))
    finally:
        backend.close()
    height, width = rows[0][0].shape[:2]
    sheet = Image.new("RGB", (width, n_images * (height + 16)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for i, (tile, sample) in enumerate(rows):
        y = i * (height + 16)
        sheet.paste(Image.fromarray(tile), (0, y + 16))
        info = sample.render_info
        label = ", ".join(
            f"{o.class_name} visib {a.visib_fract:.2f}" for o, a in zip(sample.objects, sample.annotations, strict=True)
        )
        engine = info.get("variant") or info.get("device", "")
        draw.text(
            (4, y + 2), f"#{i} {info.get('renderer')} {engine} {info.get('samples')} spp: {label}", fill=(0, 0, 0)
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out, sheet)
    return out
