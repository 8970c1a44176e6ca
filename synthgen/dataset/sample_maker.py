"""One process's sample maker: a scene's sampler and its one renderer, making sample (shard, index).

Every sample synthgen writes or streams is made here: `synthgen render`'s shard tasks (its
renderer processes and its Ray tasks, synthgen.dataset.shard_task) and the trainer's online
generation (synthgen.dataset.online) each hold one `SampleMaker` per process, so an online
sample is the sample a render of the same scene, seed and key writes into its shard (to the
renderer's float rounding).

Build it in the process that renders: Blender's Python holds one renderer per process, and
neither the renderer nor the sampler is picklable.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from synthgen.core.memory import keep_freed_pages
from synthgen.render.mitsuba_variants import VariantVerdicts
from synthgen.scene.config import SceneConfig

if TYPE_CHECKING:  # types only: the sampler, renderer and finish stage load when a maker is built
    from synthgen.finish.produce import Sample

__all__ = ["EncodedSample", "SampleMaker", "sample_key"]


def sample_key(shard: int, index: int) -> str:
    """The key of sample `index` of global shard `shard`: "SSSSSS_IIIIII" (docs/architecture.md, "Dataset on disk")."""
    return f"{shard:06d}_{index:06d}"


@dataclass(frozen=True)
class EncodedSample:
    """One made sample: its key, its tar members {"KEY.rgb.png": bytes, ...} and the Sample they encode."""

    key: str
    members: dict[str, bytes]
    sample: Sample


class SampleMaker:
    """A scene's SceneSampler and one renderer of its render.renderer, kept for every sample of this process.

    Args:
        config: the scene config (its renderer, seed and output format decide the samples).
        verdicts: Mitsuba's variant probe verdicts from the process that started this one
            (synthgen.render.mitsuba_variants), so the renderer does not probe again; or a
            function that waits for them, called once the sampler is built (a process started
            while its driver's probes still run); None: the renderer probes what it needs.
    """

    def __init__(self, config: SceneConfig, verdicts: VariantVerdicts | Callable[[], VariantVerdicts] | None = None):
        from synthgen.render.factory import make_renderer
        from synthgen.scene.sampler import SceneSampler

        keep_freed_pages()  # a renderer process: its per-image arrays reuse their pages (core.memory)
        self.config = config
        self.sampler: SceneSampler | None = SceneSampler(config)
        if callable(verdicts):
            verdicts = verdicts()
        self.renderer = make_renderer(config.render.renderer, verdicts)

    def render_sample(self, shard: int, index: int) -> EncodedSample:
        """Draw, render, finish and encode sample `index` of global shard `shard` (seed path (seed, shard, index)).

        Raises:
            RuntimeError: after `close`.
        """
        from synthgen.dataset.shards import sample_members
        from synthgen.finish.produce import produce_sample

        sampler, renderer = self.sampler, self.renderer
        if sampler is None or renderer is None:
            raise RuntimeError("SampleMaker.render_sample after close()")
        spec = sampler.sample(shard, index)
        sample = produce_sample(spec, renderer, sampler.backgrounds, sampler.poses.geometries)
        key = sample_key(shard, index)
        output = self.config.output
        members = sample_members(key, sample, output.image_format, output.jpeg_quality, output.depth)
        return EncodedSample(key, members, sample)

    def close(self) -> None:
        """Release the renderer and the sampler (idempotent); `render_sample` cannot be called after it.

        A DataLoader worker closes it on its way out, before the interpreter's exit handlers run:
        torch keeps the worker's dataset (and so this object) referenced until the modules are torn
        down, after those handlers, so whatever is still held then outlives its library's shutdown
        (nanobind reports the sampler's cached manifold3d collision meshes as leaked, on stderr).
        """
        renderer, self.renderer = self.renderer, None
        self.sampler = None
        if renderer is not None:
            renderer.close()
