"""Pick a renderer backend by name, and run one in a fresh process.

The backends import synthgen.render.base (the protocol and RenderError); only this
module imports the backends, lazily, so importing it loads neither bpy nor mitsuba.
"""

from __future__ import annotations

from synthgen.render.base import Renderer
from synthgen.render.mitsuba_variants import VariantVerdicts

__all__ = ["make_renderer", "run_in_fresh_process"]


def make_renderer(name: str, verdicts: VariantVerdicts | None = None) -> Renderer:
    """A new renderer of the named backend ("blender" or "mitsuba").

    Args:
        name: the backend.
        verdicts: for Mitsuba, the variant probe verdicts the starting process found
            (synthgen.render.mitsuba_variants.settle_variant_probes), so this process does
            not probe again; None: it probes what it needs itself. Blender ignores them.
    """
    if name == "blender":
        from synthgen.render.blender import BlenderRenderer

        return BlenderRenderer()
    if name == "mitsuba":
        from synthgen.render.mitsuba import MitsubaRenderer

        return MitsubaRenderer(verdicts=verdicts)
    raise ValueError(f"unknown renderer {name!r} (expected blender or mitsuba)")


def run_in_fresh_process(fn, *args, timeout: float | None = None):
    """fn(*args) in a newly spawned interpreter, returning its result (exceptions re-raised).

    One renderer per process: a caller that wants a renderer without holding bpy or
    mitsuba itself (the demo, benchmarks, tests comparing backends) runs it this way.
    `fn` must be importable (a module-level function).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result(timeout=timeout)
