"""The backend protocol and the factory that picks one by name.

A renderer is built once per worker process and reused for every image (Blender's
Python is not thread-safe: one renderer per process, never shared across threads).
"""

from __future__ import annotations

from typing import Protocol

from synthgen.spec import RenderResult, SceneSpec

__all__ = ["PRESETS", "RenderError", "Renderer", "make_renderer"]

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
