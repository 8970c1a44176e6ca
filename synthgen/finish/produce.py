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
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from synthgen.finish.annotate import InstanceAnnotation, annotate_instances
from synthgen.scene.spec import RenderResult, SceneSpec

__all__ = ["PosedInstance", "Sample", "produce_sample"]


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


def produce_sample(spec: SceneSpec, renderer, backgrounds, geometries: dict) -> Sample:
    """Render and finish one sample.

    Args:
        spec: the drawn scene.
        renderer: a synthgen.render.base.Renderer.
        backgrounds: a synthgen.scene.backgrounds.BackgroundLibrary.
        geometries: class name -> synthgen.scene.poses.ObjectGeometry (welded meshes).
    """
    from synthgen.finish.composite import augment_colour, composite, render_camera, warp_pose, warp_render
    from synthgen.finish.exposure import expose_render

    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return clock[-1] - clock[-2]

    # The renderer sees the spec with the window's camera; the sample keeps the spec itself.
    camera, window = render_camera(spec.camera, spec.augmentation)
    result: RenderResult = renderer.render(replace(spec, camera=camera))
    timings = {"render": lap()}
    K = spec.camera.K_array
    # K_new and Rz come from core.geometry.augmented_camera, as in the sampler's min_in_view
    # re-check: the poses annotated here are the poses the sampler accepted.
    # With the meshes, a rotation's ids and depth are rasterised exactly in the final camera.
    posed = [(o, geometries[o.class_name]) for o in spec.objects]
    meshes = [(o.instance_id, g.vertices, g.faces, g.closed, o.R_array, o.t_array) for o, g in posed]
    warped, K_new, Rz = warp_render(result, K, spec.augmentation, meshes=meshes, window=window)
    objects = [
        PosedInstance(o.instance_id, o.class_name, o.class_id, *warp_pose(o.R_array, o.t_array, Rz))
        for o in spec.objects
    ]
    timings["warp"] = lap()
    annotations = annotate_instances(
        warped.instance_ids,
        warped.depth,
        [
            (o.instance_id, geometries[o.class_name].vertices, geometries[o.class_name].faces,
             geometries[o.class_name].closed, o.R, o.t)
            for o in objects
        ],
        K_new,
    )  # fmt: skip
    timings["annotate"] = lap()
    width, height = spec.camera.width, spec.camera.height
    background, skipped = backgrounds.load_or_fallback(spec.background, width, height)
    exposed, exposure_info = expose_render(warped, spec.exposure)
    linear = composite(exposed.rgb, exposed.alpha, background)
    image = augment_colour(linear, spec.augmentation)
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
