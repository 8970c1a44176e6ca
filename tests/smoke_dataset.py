"""The 8-image smoke dataset rendered with Mitsuba for the trainer's tests (dice, 160x120).

2 shards of 4: train = global shard 0, val = global shard 1 (scenes/smoke.yaml otherwise).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from synthgen.dataset.pipeline import run_render
from synthgen.scene.config import load_scene_config

SMOKE = Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml"


def render_smoke_dataset(out: Path) -> Path:
    """Render the smoke dataset into `out` (one Mitsuba worker); returns `out`."""
    cfg = load_scene_config(SMOKE)
    cfg = replace(
        cfg,
        output=replace(cfg.output, images=8, shard_size=4, splits=(("train", 0.5), ("val", 0.5))),
        render=replace(cfg.render, renderer="mitsuba"),
    )
    run_render(cfg, out, workers=1, progress=False)
    return out
