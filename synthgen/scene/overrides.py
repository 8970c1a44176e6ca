"""A scene config with command-line overrides applied (`synthgen render`, the demo)."""

from __future__ import annotations

from dataclasses import replace

from synthgen.scene.config import SceneConfig

__all__ = ["RENDERERS", "with_overrides"]

RENDERERS = ("blender", "mitsuba")


def _positive(config: SceneConfig, field: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{config.source}: {field} override: {value!r} (expected a positive integer)")
    return value


def with_overrides(
    config: SceneConfig,
    images: int | None = None,
    shard_size: int | None = None,
    renderer: str | None = None,
    seed: int | None = None,
) -> SceneConfig:
    """`config` with the given fields replaced; None keeps the scene's value.

    Args:
        images: output.images, a positive integer.
        shard_size: output.shard_size (images per shard), a positive integer.
        renderer: render.renderer, "blender" or "mitsuba".
        seed: the dataset seed, an integer in [0, 2**63).

    Raises:
        ValueError: a bad value; the message names the scene file, the field and the expected form.
    """
    images = config.output.images if images is None else images
    shard_size = config.output.shard_size if shard_size is None else shard_size
    output = replace(
        config.output,
        images=_positive(config, "output.images", images),
        shard_size=_positive(config, "output.shard_size", shard_size),
    )
    renderer = renderer or config.render.renderer
    if renderer not in RENDERERS:
        expected = ", ".join(RENDERERS)
        raise ValueError(f"{config.source}: render.renderer override: {renderer!r} (expected one of {expected})")
    seed = config.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ValueError(f"{config.source}: seed override: {seed!r} (expected an integer in [0, 2**63))")
    return replace(config, output=output, render=replace(config.render, renderer=renderer), seed=seed)
