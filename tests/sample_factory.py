"""Hand-made Samples for shard and loader tests: boxes with exact masks, no renderer."""

from __future__ import annotations

import numpy as np

from synthgen.core.geometry import random_rotations
from synthgen.core.silhouette import mask_bbox
from synthgen.finish.annotate import InstanceAnnotation
from synthgen.finish.produce import PosedInstance, Sample
from synthgen.scene.spec import CameraSpec, LightSpec, ObjectSpec, SceneSpec


def sample_from_masks(
    rng: np.random.Generator,
    fulls: list[np.ndarray],
    classes: list[tuple[str, int]],
    ids: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    seed: int,
    numpy_scalars: bool = False,
    **sample_fields,
) -> Sample:
    """A Sample whose instance k+1 has full mask fulls[k] and class classes[k]; visibility
    from the id map. numpy_scalars: counts as numpy scalars, as real annotations may carry."""
    height, width = ids.shape
    objects, specs, annotations = [], [], []
    for i, (full, (name, class_id)) in enumerate(zip(fulls, classes, strict=True)):
        instance_id = i + 1
        R, t = random_rotations(rng), rng.uniform([-0.1, -0.1, 0.3], [0.1, 0.1, 1.5])
        objects.append(PosedInstance(instance_id, name, class_id, R, t))
        specs.append(ObjectSpec(instance_id, name, class_id, f"/cache/{name}", tuple(R.ravel()), tuple(t)))
        visible = ids == instance_id
        count = np.int64 if numpy_scalars else int
        fraction = np.float64 if numpy_scalars else float
        annotations.append(
            InstanceAnnotation(
                instance_id=instance_id,
                px_count_all=count(full.sum()),
                px_count_valid=int((full & (depth > 0)).sum()),
                px_count_visib=int(visible.sum()),
                visib_fract=fraction(visible.sum() / full.sum()),
                in_view_fract=np.float32(1.0) if numpy_scalars else 1.0,
                bbox_obj=mask_bbox(full),
                bbox_visib=mask_bbox(visible),
                mask=full,
                mask_visib=visible,
            )
        )
    spec = SceneSpec(
        camera=CameraSpec(width, height, tuple(K.ravel())),
        objects=tuple(specs),
        lights=(LightSpec((0.0, -1.0, 0.0), 100.0),),
        seed_path=(7, 0, seed),
    )
    return Sample(
        image=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        depth=depth.astype(np.float32),
        instance_ids=ids,
        K=K,
        objects=objects,
        annotations=annotations,
        spec=spec,
        **sample_fields,
    )


TINY_SCENE = """\
name: {name}
seed: {seed}
camera:
  width: 64
  height: 48
  K: [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]]
objects:
  classes: [die]
  count: [1, 2]
pose:
  mode: frustum
  z: [0.08, 0.16]
  min_in_view: 0.8
lighting:
  count: [1, 1]
output:
  images: {images}
  shard_size: 2
  image_format: png
render:
  renderer: mitsuba
  preset: fast
  samples: 1
"""


def tiny_scene_yaml(name: str, seed: int, images: int) -> str:
    """A 64x48, 1-spp Mitsuba scene of one or two dice, shards of 2: the smallest real render run."""
    return TINY_SCENE.format(name=name, seed=seed, images=images)
