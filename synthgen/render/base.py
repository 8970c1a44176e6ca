"""The backend protocol and the factory that picks one by name.

A renderer is built once per worker process and reused for every image (Blender's
Python is not thread-safe: one renderer per process, never shared across threads).
"""

from __future__ import annotations

from typing import Protocol

from synthgen.spec import RenderResult, SceneSpec

__all__ = ["PRESETS", "RenderError", "Renderer", "make_renderer", "run_in_fresh_process"]

# samples per pixel and denoiser per preset; a scene's render.samples overrides samples.
PRESETS: dict[str, dict[str, object]] = {
    "fast": {"samples": 8, "denoise": False},
    "quality": {"samples": 64, "denoise": True},
}


class RenderError(RuntimeError):
    """A backend failed to render a spec; the message names the backend and the cause."""


class Renderer(Protocol):
    """Render SceneSpecs into RenderResults; keep heavy state between calls."""

    name: str

    def render(self, spec: SceneSpec) -> RenderResult:
        """Render one image. Raises RenderError on failure (never returns a black image)."""
        ...

    def close(self) -> None:
        """Release the engine's resources."""
        ...


def make_renderer(name: str) -> Renderer:
    """A new renderer of the named backend ("blender" or "mitsuba")."""
    if name == "blender":
        from synthgen.render.blender import BlenderRenderer

        return BlenderRenderer()
    if name == "mitsuba":
        from synthgen.render.mitsuba import MitsubaRenderer

        return MitsubaRenderer()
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
