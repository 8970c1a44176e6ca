"""A picture of sampled poses: each image drawn with a margin around it, so the parts of
objects outside the frame (allowed up to 1 - min_in_view) can be seen."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synthgen.core.files import write_image_atomic

__all__ = ["write_pose_preview"]


def write_pose_preview(scene: str | Path, out: str | Path, n_images: int = 8, seed: int | None = None,
                       tile_width: int = 400) -> Path:  # fmt: skip
    """Sample `n_images` images' poses of a scene and draw them in a grid PNG."""
    from PIL import Image, ImageDraw

    from synthgen.inspect.asset_sheet import draw_scene
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.poses import ScenePoseSampler

    config = load_scene_config(scene)
    sampler = ScenePoseSampler(config)
    cam = config.camera
    scale = tile_width / cam.width
    margin = int(0.15 * cam.width * scale)
    w, h = int(cam.width * scale), int(cam.height * scale)
    K = cam.K_array.copy()
    K[:2] *= scale
    K[0, 2] += margin + (scale - 1) * 0.5
    K[1, 2] += margin + (scale - 1) * 0.5
    size = (w + 2 * margin, h + 2 * margin)
    cols = min(4, n_images)
    rows = (n_images + cols - 1) // cols
    sheet = Image.new("RGB", (cols * size[0], rows * (size[1] + 18)), (255, 255, 255))
    for i in range(n_images):
        placed = sampler.sample(shard=0, index=i, seed=seed)
        meshes = [(sampler.registry.mesh(p.name), p.R, p.t) for p in placed]
        bg = np.full((size[1], size[0], 3), 200, dtype=np.uint8)
        bg[margin : margin + h, margin : margin + w] = 120
        tile = Image.fromarray(draw_scene(meshes, K, size, background=bg))
        draw = ImageDraw.Draw(tile)
        draw.rectangle([margin - 1, margin - 1, margin + w, margin + h], outline=(255, 40, 40), width=2)
        x0, y0 = (i % cols) * size[0], (i // cols) * (size[1] + 18)
        sheet.paste(tile, (x0, y0 + 18))
        label = "  ".join(f"{p.name} z={p.t[2]:.2f} view={p.in_view_fract:.2f}" for p in placed[:2])
        more = f" +{len(placed) - 2}" if len(placed) > 2 else ""
        ImageDraw.Draw(sheet).text((x0 + 4, y0 + 3), f"#{i}: {label}{more}", fill=(0, 0, 0))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out, sheet)
    return out
