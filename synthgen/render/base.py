"""The backend protocol and the error every backend raises.

The factory that picks a backend by name is synthgen.render.factory, which imports the
backends; they import this module, never the factory.

A renderer is built once per worker process and reused for every image (Blender's
Python is not thread-safe: one renderer per process, never shared across threads).
"""

from __future__ import annotations

from typing import Protocol

from synthgen.scene.spec import RenderResult, SceneSpec

__all__ = ["RenderError", "Renderer"]


class RenderError(RuntimeError):
    """A backend failed to render a spec; the message names the backend and the cause."""


class Renderer(Protocol):
    """Render SceneSpecs into RenderResults; keep heavy state between calls."""

    name: str

    def render(self, spec: SceneSpec) -> RenderResult:
        """Render one image through spec.camera exactly: its K (fx, fy, cx, cy, any principal
        point, inside the image or not) and its size. Every array of the result is
        (spec.camera.height, spec.camera.width), pixel (u, v) the ray through K^-1 (u, v, 1).

        The finish stage renders through a window camera (synthgen.finish.composite.
        render_camera: the sample's camera with its pixel grid moved and widened to cover
        the augmented image's preimage), so a backend must take any such camera, not only
        the sample's own; tests/test_render_cross.py checks both backends on one.

        Raises RenderError on failure (never returns a black image)."""
        ...

    def close(self) -> None:
        """Release the engine's resources."""
        ...
