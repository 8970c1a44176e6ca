"""One sample from a SceneSpec: render -> pose-exact 2D warp -> annotate -> expose -> composite -> colour.

The render covers the final image's preimage under the warp (composite.render_camera:
the spec's camera with its pixel grid moved and, for a rotation, widened), so the warped
image has rendered colour at every pixel and an object is cut only where the final
frame cuts it. Annotations are computed after the geometric augmentation, from the
updated K, R, t and the warped instance map, so they describe the final image exactly. The exposure
(synthgen.finish.exposure: the rendered objects metered in the final framing and scaled
to the spec's target, before the photographic background goes behind them) and the
colour part of the augmentation run last and change rgb only, never an annotation.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from synthgen.finish.annotate import InstanceAnnotation, annotate_instances
from synthgen.scene.spec import RenderResult, SceneSpec

if TYPE_CHECKING:  # types only: the sample's stages import their modules when they run
    from synthgen.finish.composite import WarpMesh
    from synthgen.scene.backgrounds import BackgroundLibrary
    from synthgen.scene.poses import ObjectGeometry

__all__ = ["PosedInstance", "Sample", "SpecRenderer", "produce_sample"]


class SpecRenderer(Protocol):
    """What produce_sample needs of a renderer (synthgen.render.base.Renderer is one)."""

    def render(self, spec: SceneSpec) -> RenderResult:
        """Render `spec` through spec.camera exactly (synthgen.render.base.Renderer.render)."""
        ...


@dataclass(frozen=True)
class PosedInstance:
    """An object of the final image: x_cam = R x_model + t (metres), in the final camera."""

    instance_id: int
    class_name: str
    class_id: int
    R: np.ndarray
    t: np.ndarray


@dataclass
class Sample:
    """Everything a shard stores about one image (metres in memory; bop_io converts)."""

    image: np.ndarray  # (H, W, 3) uint8 sRGB
    depth: np.ndarray  # (H, W) float32 metres, 0 = no object
    instance_ids: np.ndarray  # (H, W) uint16
    K: np.ndarray  # (3, 3) final intrinsics
    objects: list[PosedInstance]
    annotations: list[InstanceAnnotation]
    spec: SceneSpec
    render_info: dict[str, Any] = field(default_factory=dict)
    background_skipped: bool = False
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage (render, warp, annotate, finish)


def produce_sample(
    spec: SceneSpec,
    renderer: SpecRenderer,
    backgrounds: BackgroundLibrary,
    geometries: Mapping[str, ObjectGeometry],
) -> Sample:
    """Render and finish one sample.

    Args:
        spec: the drawn scene.
        renderer: this process's renderer (a synthgen.render.base.Renderer).
        backgrounds: the scene's backgrounds (SceneSampler.backgrounds).
        geometries: class name -> welded mesh of every class in the spec (SceneSampler.poses.geometries).
    """
    from synthgen.finish.composite import render_camera, warp_pose, warp_render

    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return clock[-1] - clock[-2]

    # The renderer sees the spec with the window's camera; the sample keeps the spec itself.
    camera, window = render_camera(spec.camera, spec.augmentation)
    result: RenderResult = renderer.render(replace(spec, camera=camera))
    timings = {"render": lap()}
    # K_new and Rz come from core.geometry.augmented_camera, as in the sampler's min_in_view
    # re-check: the poses annotated here are the poses the sampler accepted.
    # With the meshes, a rotation's ids and depth are rasterised exactly in the final camera.
    meshes = _posed_meshes(geometries, [(o.instance_id, o.class_name, o.R_array, o.t_array) for o in spec.objects])
    warped, K_new, Rz = warp_render(result, spec.camera.K_array, spec.augmentation, meshes=meshes, window=window)
    objects = [
        PosedInstance(o.instance_id, o.class_name, o.class_id, *warp_pose(o.R_array, o.t_array, Rz))
        for o in spec.objects
    ]
    timings["warp"] = lap()
    final_meshes = _posed_meshes(geometries, [(o.instance_id, o.class_name, o.R, o.t) for o in objects])
    annotations = annotate_instances(warped.instance_ids, warped.depth, final_meshes, K_new)
    timings["annotate"] = lap()
    image, skipped, exposure_info = _finished_image(spec, warped, backgrounds)
    timings["finish"] = lap()
    return Sample(
        image=image,
        depth=warped.depth.astype(np.float32),
        instance_ids=warped.instance_ids,
        K=K_new,
        objects=objects,
        annotations=annotations,
        spec=spec,
        render_info={
            **result.info,
            "render_window": list(window[:2]) + [camera.width, camera.height],
            "exposure": exposure_info,
        },
        background_skipped=bool(skipped),
        timings=timings,
    )


def _posed_meshes(
    geometries: Mapping[str, ObjectGeometry], posed: list[tuple[int, str, np.ndarray, np.ndarray]]
) -> list[WarpMesh]:
    """(instance_id, vertices, faces, closed, R, t) of each (instance_id, class name, R, t): what
    warp_render and annotate_instances rasterise."""
    out = []
    for instance_id, name, R, t in posed:
        g = geometries[name]
        out.append((instance_id, g.vertices, g.faces, g.closed, R, t))
    return out


def _finished_image(
    spec: SceneSpec, warped: RenderResult, backgrounds: BackgroundLibrary
) -> tuple[np.ndarray, bool, dict]:
    """The warped render exposed, composited over the spec's background and colour-augmented.

    Returns:
        ((H, W, 3) uint8 sRGB image, whether the background photo was skipped, the exposure's info).
    """
    from synthgen.finish.composite import augment_colour, composite
    from synthgen.finish.exposure import expose_render

    background, skipped = backgrounds.load_or_fallback(spec.background, spec.camera.width, spec.camera.height)
    exposed, exposure_info = expose_render(warped, spec.exposure)
    linear = composite(exposed.rgb, exposed.alpha, background)
    return augment_colour(linear, spec.augmentation), skipped, exposure_info
