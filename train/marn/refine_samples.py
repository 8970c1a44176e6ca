"""MARN's training samples: ground-truth poses perturbed as in the method, rendered in the loader's workers.

The method (3.4.3) trains MARN on "angular perturbations (5 deg to 45 deg) and/or translational
perturbations (0 to 1 relative to the object's diameter)" of the true poses, each re-rendered, with
the relative transformation back to the truth as the target. `perturb_pose` draws one: a rotation
by an angle uniform in ROTATION_RANGE_DEG about a uniformly random axis, applied in the camera
frame (R_0 = dR R), and a shift of the translation by a length uniform in SHIFT_RANGE_DIAMETERS
times the diameter along a uniformly random direction. Both, every time (ours: "and/or" read as
"both"; a small draw of either is the "or").

`RefineSamples` is a train.data.streams sample hook (StreamOptions.sample_hook): it runs where the sample is decoded, in
a DataLoader worker when the loader has workers, so the renders overlap the training step. For up
to `crops_per_image` instances of a sample (valid, at least MIN_VISIB visible, picked at random)
it perturbs the pose, cuts the masked image crop around the perturbed pose and renders the object
there (train.marn.refiner.refinement_crops, train.marn.crop_render.CropRenderer: one renderer per process,
made on first use). It adds to the sample's extras (train.data.batch.TensorSample.extras), padded to
`crops_per_image` rows:

    ref_image   (P, 3, S, S) float32 image crops (masked)
    ref_render  (P, 3, S, S) float32 renders at the perturbed poses
    ref_R0      (P, 3, 3)    the perturbed rotations;  ref_t0 (P, 3) translations, metres
    ref_R       (P, 3, 3)    the true rotations;       ref_t  (P, 3) translations, metres
    ref_side    (P,)         the crop windows' sides, image pixels (for the "deepim" update)
    ref_class   (P,)         int64 class index in the run's classes (0 for padding)
    ref_valid   (P,)         bool, True for real rows

The draws come from the stream's generator (seeded by seed, epoch and worker), so a run's samples
are reproducible for the same number of workers. `refine_rows` reads a collated batch's ref_* extras
back as `RefineRows`, the real rows flattened over the batch's images: this module alone names them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from train.data.batch import Batch, TensorSample
from train.marn.crop_render import CropRenderer
from train.marn.refiner import RefineCrops, refinement_crops, render_crops

__all__ = [
    "MIN_VISIB",
    "ROTATION_RANGE_DEG",
    "SHIFT_RANGE_DIAMETERS",
    "RefineRows",
    "RefineSamples",
    "perturb_pose",
    "process_renderer",
    "refine_rows",
]

ROTATION_RANGE_DEG = (5.0, 45.0)
SHIFT_RANGE_DIAMETERS = (0.0, 1.0)
MIN_VISIB = 0.3  # instances less visible than this give no training crop
MIN_DEPTH_FRACTION = 0.5  # a shifted translation keeps at least this fraction of the true depth

_RENDERERS: dict[tuple[str | None, int], CropRenderer] = {}


def process_renderer(variant: str | None, spp: int) -> CropRenderer:
    """This process's CropRenderer for (variant, spp), made on first use (Mitsuba: one per process)."""
    key = (variant, int(spp))
    if key not in _RENDERERS:
        _RENDERERS[key] = CropRenderer(variant, spp)
    return _RENDERERS[key]


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def perturb_pose(
    R: np.ndarray,
    t: np.ndarray,
    diameter: float,
    rng: np.random.Generator,
    rotation_deg: tuple[float, float] = ROTATION_RANGE_DEG,
    shift: tuple[float, float] = SHIFT_RANGE_DIAMETERS,
) -> tuple[np.ndarray, np.ndarray]:
    """(R_0, t_0): (R, t) turned by an angle in `rotation_deg` (degrees) and shifted by `shift` diameters.

    The rotation is about a random axis in the camera frame; the shift along a random direction,
    redrawn when it would bring the object closer than MIN_DEPTH_FRACTION of its depth.

    Raises:
        ValueError: a range with low > high or a negative bound.
    """
    for name, (lo, hi) in (("rotation_deg", rotation_deg), ("shift", shift)):
        if not 0 <= lo <= hi:
            raise ValueError(f"{name} must be a range 0 <= low <= high, got {(lo, hi)}")
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    angle = math.radians(rng.uniform(*rotation_deg))
    R0 = _axis_angle(_unit_vector(rng), angle) @ R
    length = rng.uniform(*shift) * float(diameter)
    for _ in range(100):
        t0 = t + length * _unit_vector(rng)
        if t0[2] >= MIN_DEPTH_FRACTION * t[2]:
            break
    else:  # pragma: no cover - a shift of more than half the depth in every direction drawn
        t0 = t.copy()
    return R0, t0


class RefineSamples:
    """A ShardStream sample hook adding MARN's perturbed crops (module docstring); picklable.

    Args:
        models_dir: the BOP models folder the renders read.
        obj_ids: the run's classes' BOP ids, in class-index order.
        box_corners: (C, 8, 3) the classes' model boxes, metres. diameters: (C,) metres.
        crop_size: S. window: "zoom" or "fixed" (train.marn.crop_window).
        crops_per_image: P, the most crops taken from one sample.
        spp, variant: the crop renderer's (train.marn.crop_render.CropRenderer).
        rotation_deg, shift: the perturbation ranges (`perturb_pose`).
        min_visib: instances less visible than this are left out.
    """

    def __init__(
        self,
        models_dir: str,
        obj_ids: Sequence[int],
        box_corners: np.ndarray,
        diameters: np.ndarray,
        crop_size: int,
        window: str = "zoom",
        crops_per_image: int = 4,
        spp: int = 4,
        variant: str | None = None,
        rotation_deg: tuple[float, float] = ROTATION_RANGE_DEG,
        shift: tuple[float, float] = SHIFT_RANGE_DIAMETERS,
        min_visib: float = MIN_VISIB,
    ):
        if int(crops_per_image) < 1:
            raise ValueError(f"crops_per_image must be >= 1, got {crops_per_image}")
        self.models_dir = str(models_dir)
        self.obj_ids = [int(i) for i in obj_ids]
        self.box_corners = np.asarray(box_corners, np.float32)
        self.diameters = np.asarray(diameters, np.float64)
        self.crop_size = int(crop_size)
        self.window = window
        self.crops_per_image = int(crops_per_image)
        self.spp = int(spp)
        self.variant = variant
        self.rotation_deg = tuple(rotation_deg)
        self.shift = tuple(shift)
        self.min_visib = float(min_visib)
        self._index = {obj_id: k for k, obj_id in enumerate(self.obj_ids)}

    def chosen(self, sample: TensorSample, rng: np.random.Generator) -> list[int]:
        """Indices of the sample's instances that get a crop: valid, of a run class, visible enough."""
        valid = sample.valid.numpy()
        visib = sample.visib_fract.numpy()
        ids = sample.obj_ids.numpy()
        usable = [
            i
            for i in range(len(valid))
            if valid[i] and int(ids[i]) in self._index and not (visib[i] < self.min_visib)  # NaN: unknown, kept
        ]
        order = rng.permutation(len(usable))
        return [usable[j] for j in order[: self.crops_per_image]]

    def __call__(self, sample: TensorSample, rng: np.random.Generator) -> TensorSample:
        P, S = self.crops_per_image, self.crop_size
        picked = self.chosen(sample, rng)
        out = {
            "ref_image": torch.zeros(P, 3, S, S),
            "ref_render": torch.zeros(P, 3, S, S),
            "ref_R0": torch.eye(3).repeat(P, 1, 1),
            "ref_t0": torch.zeros(P, 3),
            "ref_R": torch.eye(3).repeat(P, 1, 1),
            "ref_t": torch.zeros(P, 3),
            "ref_side": torch.ones(P),
            "ref_class": torch.zeros(P, dtype=torch.int64),
            "ref_valid": torch.zeros(P, dtype=torch.bool),
        }
        if picked:
            self._fill(out, sample, picked, rng)
        return dataclasses.replace(sample, extras={**sample.extras, **out})

    def _fill(
        self, out: dict[str, torch.Tensor], sample: TensorSample, picked: list[int], rng: np.random.Generator
    ) -> None:
        """Perturb, crop and render the picked instances into the first rows of `out`."""
        S = self.crop_size
        n = len(picked)
        classes = [self._index[int(sample.obj_ids[i])] for i in picked]
        R_gt = sample.R[picked].double()
        t_gt = sample.t[picked].double()
        perturbed = [
            perturb_pose(
                R_gt[j].numpy(), t_gt[j].numpy(), self.diameters[classes[j]], rng, self.rotation_deg, self.shift
            )
            for j in range(n)
        ]
        R0 = torch.from_numpy(np.stack([p[0] for p in perturbed]))
        t0 = torch.from_numpy(np.stack([p[1] for p in perturbed]))
        K = sample.K.double().expand(n, 3, 3)
        renderer = process_renderer(self.variant, self.spp)
        seed = int(rng.integers(0, 2**31 - n))
        ids = [self.obj_ids[c] for c in classes]

        def render(windows: Any) -> torch.Tensor:
            return render_crops(renderer.render_many, self.models_dir, ids, R0, t0, windows, seed)

        crops = refinement_crops(
            sample.image[None].float(), torch.zeros(n, dtype=torch.int64), K, R0, t0,
            torch.from_numpy(self.box_corners[classes]), S, self.window, render,
        )  # fmt: skip
        out["ref_image"][:n] = crops.image
        out["ref_render"][:n] = crops.render
        out["ref_R0"][:n] = R0.float()
        out["ref_t0"][:n] = t0.float()
        out["ref_R"][:n] = R_gt.float()
        out["ref_t"][:n] = t_gt.float()
        out["ref_side"][:n] = crops.side
        out["ref_class"][:n] = torch.tensor(classes)
        out["ref_valid"][:n] = True


@dataclass(frozen=True)
class RefineRows:
    """A batch's real refinement rows (`refine_rows`), N over all its images, on one device.

    Attributes:
        image, render: (N, 3, S, S) float32 the masked image crops and the renders at the perturbed poses.
        R0, t0: (N, 3, 3), (N, 3) the perturbed poses, metres, camera frame.
        R, t: (N, 3, 3), (N, 3) the true poses.
        side: (N,) the crop windows' sides, image pixels. classes: (N,) int64 class indices.
        image_index: (N,) int64 the row's image in the batch. K: (N, 3, 3) that image's intrinsics.
    """

    image: torch.Tensor
    render: torch.Tensor
    R0: torch.Tensor
    t0: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    side: torch.Tensor
    classes: torch.Tensor
    image_index: torch.Tensor
    K: torch.Tensor

    def __len__(self) -> int:
        return len(self.classes)

    @property
    def crops(self) -> RefineCrops:
        """The rows' crops, as train.marn.refiner reads them (iteration 1's input)."""
        return RefineCrops(self.image, self.render, self.side)


def refine_rows(batch: Batch, device: torch.device | str = "cpu") -> RefineRows:
    """The batch's real crop rows (its RefineSamples extras), flattened over its images, on `device`."""
    extras = batch.extras
    valid = extras["ref_valid"].reshape(-1)
    P = extras["ref_valid"].shape[1]

    def rows(name: str) -> torch.Tensor:
        v = extras[name]
        return v.reshape(-1, *v.shape[2:])[valid].to(device)

    image_index = torch.arange(len(extras["ref_valid"])).repeat_interleave(P)[valid].to(device)
    return RefineRows(
        image=rows("ref_image"), render=rows("ref_render"), R0=rows("ref_R0"), t0=rows("ref_t0"),
        R=rows("ref_R"), t=rows("ref_t"), side=rows("ref_side"), classes=rows("ref_class"),
        image_index=image_index, K=batch.K.to(device)[image_index],
    )  # fmt: skip
