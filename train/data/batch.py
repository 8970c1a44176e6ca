"""A sample's tensors and a batch of them: what the streams yield (`TensorSample`) and the loaders collate (`Batch`).

A sample becomes fixed-size tensors with its instances padded to `max_objects` M
(`sample_to_tensors`; docs/architecture.md, "Dataset on disk"; units converted by
synthgen.dataset.bop_io on decode), and B samples become one `Batch`, each tensor stacked along a
new dim 0 (`collate_samples`, the loaders' collate_fn). Every reader of a batch (the methods'
targets and losses, the evaluation, the loop) reads its attributes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from synthgen.dataset.shards import SampleError
from train.data.decoded import ArraySample

__all__ = ["Batch", "TensorSample", "collate_samples", "sample_to_tensors"]

# The fields that are None when a sample does not have them (collate_samples needs all or none).
_OPTIONAL = ("K_source", "masks", "masks_visib")


@dataclass(frozen=True)
class TensorSample:
    """One sample's tensors (`sample_to_tensors`), M instance slots, the sample's instances first.

    Attributes:
        image: (3, H, W) float32 in [0, 1], sRGB as stored (or resized to the network input).
        K: (3, 3) float32 pixels, the intrinsics of `image`.
        obj_ids: (M,) int64 BOP object ids, 0 for padding (BOP ids start at 1).
        R: (M, 3, 3) float32 rotations model -> camera; identity for padding.
        t: (M, 3) float32 translations model -> camera, metres, camera frame; 0 for padding.
        visib_fract: (M,) float32 (BOP gt_info); 0 for padding, NaN when the sample has no gt_info.
        bbox_visib: (M, 4) float32 (x, y, w, h) pixels (BOP gt_info); -1 for padding, NaN when no gt_info.
        valid: (M,) bool, True for the sample's real instances.
        key: the sample key.
        K_source: (3, 3) float32, only after a train.data.transforms resize: K of the image as stored.
        masks: (M, H, W) bool full silhouettes (False for padding), only with decode_masks.
        masks_visib: (M, H, W) bool visible pixels, only with decode_masks.
        extras: tensors a method's sample hook adds, by name (train.marn.refine_samples: the ref_* crops).
    """

    image: torch.Tensor
    K: torch.Tensor
    obj_ids: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    visib_fract: torch.Tensor
    bbox_visib: torch.Tensor
    valid: torch.Tensor
    key: str
    K_source: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    masks_visib: torch.Tensor | None = None
    extras: Mapping[str, torch.Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class Batch:
    """B samples collated (`collate_samples`): each of TensorSample's tensors with a leading batch dim.

    Attributes:
        image: (B, 3, H, W) float32 in [0, 1]; at a method's input size (train.data.streams.make_loader
            with input_size), N x N.
        K: (B, 3, 3) float32 pixels, the intrinsics of `image` (of the network input after a resize).
        obj_ids: (B, M) int64 BOP object ids, 0 for padding.
        R: (B, M, 3, 3) float32 rotations model -> camera; identity for padding.
        t: (B, M, 3) float32 translations model -> camera, metres, camera frame; 0 for padding.
        visib_fract: (B, M) float32; 0 for padding, NaN where a sample has no gt_info.
        bbox_visib: (B, M, 4) float32 (x, y, w, h) pixels; -1 for padding, NaN where no gt_info.
        valid: (B, M) bool, True for real instances.
        key: the B sample keys.
        K_source: (B, 3, 3) float32 K of the images as stored, after a resize; else None.
        masks, masks_visib: (B, M, H, W) bool, with decode_masks; else None.
        extras: the sample hook's tensors by name, each (B, ...).
    """

    image: torch.Tensor
    K: torch.Tensor
    obj_ids: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    visib_fract: torch.Tensor
    bbox_visib: torch.Tensor
    valid: torch.Tensor
    key: list[str]
    K_source: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    masks_visib: torch.Tensor | None = None
    extras: Mapping[str, torch.Tensor] = field(default_factory=dict)

    @property
    def K_stored(self) -> torch.Tensor:
        """(B, 3, 3) the intrinsics of the images as stored: K_source after a resize, else K."""
        return self.K if self.K_source is None else self.K_source

    def instances(self) -> Iterator[tuple[int, list[int], list[tuple[np.ndarray, np.ndarray]]]]:
        """(row, obj_ids, poses) of each image, real instances only; poses (R (3, 3), t (3,) metres) float64."""
        valid = self.valid.numpy()
        for b in range(valid.shape[0]):
            m = np.flatnonzero(valid[b])
            ids = [int(i) for i in self.obj_ids[b, m]]
            poses = [(self.R[b, i].double().numpy(), self.t[b, i].double().numpy()) for i in m]
            yield b, ids, poses

    def head(self, n: int) -> Batch:
        """The first n images of the batch (all of them when n >= B)."""
        return self._map(lambda v: v[:n])

    def pin_memory(self) -> Batch:
        """The batch in page-locked memory (what a DataLoader with pin_memory calls)."""
        return self._map(lambda v: v.pin_memory())

    def _map(self, fn: Any) -> Batch:
        tensors = {
            f.name: fn(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        return dataclasses.replace(
            self,
            **tensors,
            key=self.key[: len(tensors["image"])],
            extras={k: fn(v) for k, v in self.extras.items()},
        )


def sample_to_tensors(
    sample: ArraySample, max_objects: int = 8, decode_masks: bool = False, source: str | None = None
) -> TensorSample:
    """One decoded sample as fixed-size tensors (`TensorSample`).

    Args:
        sample: the decoded sample (train.data.decoded.array_sample), maybe transformed.
        max_objects: M, the number of instance slots; the sample's instances come first.
        decode_masks: also return masks and masks_visib, (M, H, W) bool.
        source: how errors name the sample (default: its key).

    Raises:
        ValueError: the sample has more instances than max_objects, or has no masks
            while decode_masks is set; the message names the sample.
        SampleError: a gt_info record without a number visib_fract or 4-number bbox_visib.
    """
    source = source or sample.key
    n = len(sample.obj_ids)
    if n > max_objects:
        raise ValueError(f"{source}: {n} objects but max_objects={max_objects}; raise max_objects to at least {n}")
    image = np.ascontiguousarray(sample.image.transpose(2, 0, 1))
    obj_ids = np.zeros(max_objects, np.int64)
    R = np.tile(np.eye(3, dtype=np.float32), (max_objects, 1, 1))
    t = np.zeros((max_objects, 3), np.float32)
    valid = np.zeros(max_objects, bool)
    obj_ids[:n] = sample.obj_ids
    valid[:n] = True
    for i, (R_i, t_i) in enumerate(sample.poses):
        R[i], t[i] = R_i, t_i
    visib_fract, bbox_visib = _visibility(sample, max_objects, source)
    return TensorSample(
        image=torch.from_numpy(image).float().div_(255.0),
        K=torch.from_numpy(np.asarray(sample.K, np.float32)),
        obj_ids=torch.from_numpy(obj_ids),
        R=torch.from_numpy(R),
        t=torch.from_numpy(t),
        visib_fract=torch.from_numpy(visib_fract),
        bbox_visib=torch.from_numpy(bbox_visib),
        valid=torch.from_numpy(valid),
        key=sample.key,
        # the intrinsics of the image as stored, before train.data.transforms resized it
        K_source=None if sample.K_source is None else torch.from_numpy(np.asarray(sample.K_source, np.float32)),
        masks=_padded_masks(sample, "masks", max_objects, source) if decode_masks else None,
        masks_visib=_padded_masks(sample, "masks_visib", max_objects, source) if decode_masks else None,
    )


def _visibility(sample: ArraySample, max_objects: int, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(M,) visib_fract and (M, 4) bbox_visib of the gt_info records, padded (TensorSample's docstring)."""
    n = len(sample.obj_ids)
    visib_fract = np.zeros(max_objects, np.float32)
    bbox_visib = np.full((max_objects, 4), -1.0, np.float32)
    if sample.gt_info is None:  # e.g. an imported BOP split without gt_info: unknown, not "invisible"
        visib_fract[:n], bbox_visib[:n] = np.nan, np.nan
        return visib_fract, bbox_visib
    for i, info in enumerate(sample.gt_info):
        for name, target in (("visib_fract", visib_fract), ("bbox_visib", bbox_visib)):
            try:
                target[i] = info[name]
            except (KeyError, TypeError, ValueError) as exc:
                why = f"no {name!r}" if isinstance(exc, KeyError) else f"{name} {info[name]!r} ({exc})"
                raise SampleError(f"{source}: gt_info.json: instance {i}: {why}", key=sample.key,
                                  member="gt_info.json", instance=i) from exc  # fmt: skip
    return visib_fract, bbox_visib


def _padded_masks(sample: ArraySample, name: str, max_objects: int, source: str) -> torch.Tensor:
    """(M, H, W) bool: the sample's masks (`name`: "masks" or "masks_visib"), then False for padding."""
    masks = getattr(sample, name)
    if masks is None:
        raise ValueError(
            f"{source}: no {name.replace('masks', 'mask')}.json member; this dataset has no masks, "
            "so leave decode_masks off"
        )
    height, width = sample.image.shape[:2]
    out = np.zeros((max_objects, height, width), bool)
    out[: len(sample.obj_ids)] = masks
    return torch.from_numpy(out)


def _present(sample: TensorSample) -> set[str]:
    """The names of a sample's fields that it has: the tensors, its optional ones that are set, its extras."""
    names = {f.name for f in dataclasses.fields(TensorSample)} - {"key", "extras", *_OPTIONAL}
    return names | {name for name in _OPTIONAL if getattr(sample, name) is not None} | set(sample.extras)


def collate_samples(samples: Sequence[TensorSample]) -> Batch:
    """Stack the tensors of `sample_to_tensors` samples along a new dim 0 into a Batch; the keys become a list.

    Raises:
        ValueError: samples with different fields or shapes (e.g. two image sizes); names the keys.
    """
    if not samples:
        raise ValueError("cannot collate an empty batch")
    keys = [sample.key for sample in samples]
    fields = _present(samples[0])
    for sample in samples:
        if _present(sample) != fields:
            raise ValueError(f"samples {keys[0]} and {sample.key} have different fields: {fields ^ _present(sample)}")

    def value(sample: TensorSample, name: str) -> torch.Tensor:
        return sample.extras[name] if name in sample.extras else getattr(sample, name)

    stacked = {}
    for name in sorted(fields):
        shapes = {tuple(value(sample, name).shape) for sample in samples}
        if len(shapes) > 1:
            by_key = {sample.key: tuple(value(sample, name).shape) for sample in samples}
            raise ValueError(f"cannot batch {name!r} of different shapes: {by_key}")
        stacked[name] = torch.stack([value(sample, name) for sample in samples])
    extras = {name: stacked.pop(name) for name in samples[0].extras}
    return Batch(**stacked, key=keys, extras=extras)
