"""The two-stage PPN's pool of recent training images, from which stage 2 draws its crops.

Stage 2 (train.ppn.two_stage_network.CropNet) learns from many independent crops: a batch of 16 images
holds some 50 instances, strongly correlated (one background, one light). The pool keeps the last
`capacity` training images (uint8, at the network's input size) with their eligible instances
(valid, in front of the camera, centre inside the image, at least `min_visib` visible; an unknown
visib_fract counts as visible) and, for each, stage 1's detached prediction at its centre cell
from the step that trained on it. `sample` draws instances uniformly over the pool, so a step's
crops come from many images.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import torch

__all__ = ["CropPool", "PoolSample"]


@dataclass
class PoolSample:
    """Instances drawn from the pool.

    Attributes:
        images: (I, 3, N, N) uint8, the distinct images they are in.
        image_index: (n,) int64 into images. K: (n, 3, 3) float32 of the input.
        classes: (n,) int64. R: (n, 3, 3) float32. t: (n, 3) float32, metres.
        uv: (n, 2) float32 true centres, pixels. size: (n,) float32 true apparent sizes, pixels.
        pred_uv: (n, 2), pred_size: (n,) stage 1's prediction at the centre cell (NaN: none yet).
    """

    images: torch.Tensor
    image_index: torch.Tensor
    K: torch.Tensor
    classes: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    uv: torch.Tensor
    size: torch.Tensor
    pred_uv: torch.Tensor
    pred_size: torch.Tensor


@dataclass
class _Entry:
    image: torch.Tensor  # (3, N, N) uint8
    K: torch.Tensor  # (3, 3)
    classes: torch.Tensor  # (m,)
    R: torch.Tensor  # (m, 3, 3)
    t: torch.Tensor  # (m, 3)
    uv: torch.Tensor  # (m, 2)
    size: torch.Tensor  # (m,)
    pred_uv: torch.Tensor  # (m, 2)
    pred_size: torch.Tensor  # (m,)


class CropPool:
    """The last `capacity` images and their eligible instances (module docstring).

    Args:
        capacity: images kept. min_visib: the least visib_fract of an eligible instance.
    """

    def __init__(self, capacity: int, min_visib: float):
        self.capacity = int(capacity)
        self.min_visib = float(min_visib)
        self._entries: deque[_Entry] = deque(maxlen=self.capacity)

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def instances(self) -> int:
        """Eligible instances in the pool."""
        return sum(len(e.classes) for e in self._entries)

    def add(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        classes: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        eligible: torch.Tensor,
        visib_fract: torch.Tensor,
        uv: torch.Tensor,
        size: torch.Tensor,
        pred_uv: torch.Tensor,
        pred_size: torch.Tensor,
    ) -> None:
        """Add a batch: images (B, 3, N, N) float in [0, 1]; per instance (B, M, ...) as PoolSample's fields.

        `eligible` (B, M) bool marks the instances that are targets at all (valid, in front, centre inside);
        the visibility rule is applied here. Images without an eligible instance are not kept.
        """
        keep = eligible & ~(visib_fract < self.min_visib)
        as_bytes = (images.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu()
        for b in range(images.shape[0]):
            m = keep[b].nonzero().flatten().cpu()
            if len(m) == 0:
                continue
            self._entries.append(
                _Entry(
                    as_bytes[b].contiguous(),
                    K[b].detach().float().cpu(),
                    classes[b, m].cpu(),
                    R[b, m].detach().float().cpu(),
                    t[b, m].detach().float().cpu(),
                    uv[b, m].detach().float().cpu(),
                    size[b, m].detach().float().cpu(),
                    pred_uv[b, m].detach().float().cpu(),
                    pred_size[b, m].detach().float().cpu(),
                )
            )

    def sample(self, n: int, generator: torch.Generator) -> PoolSample | None:
        """`n` instances drawn uniformly without replacement (all of them when fewer); None for an empty pool."""
        pairs = [(i, j) for i, e in enumerate(self._entries) for j in range(len(e.classes))]
        if not pairs:
            return None
        order = torch.randperm(len(pairs), generator=generator)[:n].tolist()
        chosen = [pairs[k] for k in order]
        images = sorted({i for i, _ in chosen})
        where = {i: k for k, i in enumerate(images)}
        entries = self._entries

        def gather(field: str) -> torch.Tensor:
            return torch.stack([getattr(entries[i], field)[j] for i, j in chosen])

        return PoolSample(
            images=torch.stack([entries[i].image for i in images]),
            image_index=torch.tensor([where[i] for i, _ in chosen], dtype=torch.long),
            K=torch.stack([entries[i].K for i, _ in chosen]),
            classes=gather("classes"),
            R=gather("R"),
            t=gather("t"),
            uv=gather("uv"),
            size=gather("size"),
            pred_uv=gather("pred_uv"),
            pred_size=gather("pred_size"),
        )
