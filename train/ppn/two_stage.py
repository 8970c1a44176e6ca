"""The two-stage PPN (train.ppn.two_stage_network) as a training method: `python -m train ppn --size cpu`.

config   run.json "method_config" = the fields of train.ppn.two_stage_network.TwoStageConfig
         (design "two_stage" tells it from the method's PPN, train.ppn.method)
targets  train.ppn.objectness.objectness_targets: class-agnostic grid targets
loss     stage 1 (train.ppn.objectness.objectness_losses): "objectness" (focal, over the positives),
         "offset" (cells), "size" (log); stage 2 on `crops_per_step` crops drawn from the pool
         of recent images (train.ppn.crop_pool): "class" (cross-entropy), "rot" (the true class's
         anchors against a soft target, train.ppn.crop_rotation.CropRotationHead), "residual" (L1 of
         du, dv in crop sides and dlog s), each times its weight; "total" is their sum
crops    a drawn instance is cropped at its true centre and size moved by Gaussian noise whose
         widths follow stage 1's measured errors (a running mean of its centre error over the
         apparent size and of its log-size error at the centre cells of the instances at least
         min_crop_visib visible, those stage 2 trains on; `jitter`), and turned about its centre by a
         uniform roll within crop_roll_deg, its rotation and residual targets with it (CropSpec.roll);
         after `own_crops_after` of the planned steps, half of them sit at stage 1's own
         prediction from the step that trained on the image instead (when it is within half a
         crop of the truth)
predict  stage 1's proposals (train.ppn.objectness.proposals, threshold detection_threshold) ->
         one crop each at its centre and size -> class, rotation and the corrected centre and
         size -> t_z = f d_class / s; confidence = objectness x class probability
classify the crop network's class on a crop at the instance's true centre, of stage 1's size at
         that cell (so that the class accuracy measures the classifier and the detection rates
         the detector)
resume   the checkpoint holds the network (and the loop the optimiser, data position and RNG),
         not the crop pool, the error means or the crop noise's generator: a resumed run refills
         the pool from its next batches and restarts the noise widths, so from the resume on it
         differs from an uninterrupted run (its weights and schedule do not). The pool is 256
         images of 300 KB; keeping it would make every checkpoint 80 MB.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from train.backbones.weights import load_state_dict_file
from train.data.batch import Batch
from train.data.objects import rotations_with_identity
from train.method import Detection, MethodContext, ParameterGroup, Prediction, StepInfo
from train.ppn.crop_pool import CropPool
from train.ppn.crop_rotation import CROP_MARGIN, ray_rotation
from train.ppn.crop_spec import CropSpec, translation_from_centre
from train.ppn.objectness import GridPoses, GridTargets, decode_grid, objectness_losses, objectness_targets, proposals
from train.ppn.two_stage_network import TwoStageConfig, TwoStagePPN

__all__ = [
    "JITTER_RANGE",
    "TwoStageMethod",
    "TwoStageRaw",
    "assignment_recall",
    "jitter_from_errors",
    "new_config",
    "read_config",
]

JITTER_START = 0.15  # noise widths before stage 1 has been measured
JITTER_RANGE = (0.03, 0.25)  # the noise widths are kept in this range
ERROR_MOMENTUM = 0.95  # the running mean of stage 1's errors
OWN_CROP_MAX = (0.5, 0.5)  # an own prediction is used when within half a crop side and 0.5 in log size
CPU_CHANNELS_LAST = True  # as train.ppn.method: the CPU step in NHWC (BENCHMARKS.md, "Training step")


# A new run's crops_per_step = this x the batch size (128 at the default 16). Stage 1 holds most of
# the step; 256 crops of 32 px added a quarter to it, steps stage 1 lost, while the class they bought
# was limited by the data (BENCHMARKS.md, "Learning run ... 60 min" and "Stage 2's budget").
CROPS_PER_IMAGE = 8


# A new run's training crops are turned by up to this much (TwoStageConfig.crop_roll_deg): the data's
# rotations are uniform, so a roll of the crop is another view of the same distribution, and each
# instance shows the crop network many; stored runs without the field trained without it.
NEW_RUN_CROP_ROLL_DEG = 180.0


def new_config(settings: Any, num_classes: int, input_size: int | None = None) -> dict[str, Any]:
    """A new run's method_config: TwoStageConfig's defaults for the run's classes, CROPS_PER_IMAGE
    crops per image of the batch (stage 2's share of the step stays the same at any batch size),
    turned training crops (NEW_RUN_CROP_ROLL_DEG), one shared set of rotation anchors when there are
    several classes (each anchor then learns from every crop; for the built-in toys, whose model
    frames agree) and the input side `input_size` (None: the default 320)."""
    crops = CROPS_PER_IMAGE * int(getattr(settings, "batch_size", 16))
    extra = {} if input_size is None else {"input_size": int(input_size)}
    return dataclasses.asdict(
        TwoStageConfig(
            num_classes=num_classes,
            crops_per_step=crops,
            crop_roll_deg=NEW_RUN_CROP_ROLL_DEG,
            rotation_output="shared" if num_classes > 1 else "per_class",
            **extra,
        )
    )


def read_config(config: Mapping[str, Any]) -> TwoStageConfig:
    """A stored method_config -> TwoStageConfig.

    Raises:
        ValueError: an unknown key, naming it, or a bad value.
    """
    known = {f.name for f in dataclasses.fields(TwoStageConfig)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(f"two-stage PPN method_config: unknown keys {unknown} (known: {sorted(known)})")
    return TwoStageConfig(**config)


def jitter_from_errors(centre_err: float, log_size_err: float) -> tuple[float, float]:
    """Gaussian noise widths for the training crops from stage 1's mean absolute errors.

    The mean absolute value of a Gaussian is sigma sqrt(2 / pi), so sigma = mean / 0.798; each is
    kept within JITTER_RANGE.
    """
    lo, hi = JITTER_RANGE
    scale = math.sqrt(math.pi / 2)
    return min(hi, max(lo, centre_err * scale)), min(hi, max(lo, log_size_err * scale))


@dataclass
class TwoStageRaw:
    """Prediction.raw of the two-stage PPN: the images and K it saw and stage 1's decoded grid."""

    images: torch.Tensor
    K: torch.Tensor
    grid: GridPoses


class TwoStageMethod:
    """The two-stage PPN (module docstring); satisfies train.method.Method.

    Args:
        config: the architecture and training options (num_classes = the run's classes).
        context: settings, classes, pose statistics and device.
    """

    name = "ppn"
    detects = True
    log_fields = (
        "objectness",
        "offset",
        "size",
        "class",
        "rot",
        "residual",
        "recall_p99",
        "recall_threshold",
        "jitter_centre",
        "jitter_size",
    )

    def __init__(self, config: TwoStageConfig, context: MethodContext):
        self.cfg = config
        self.settings = context.settings
        self.objects = context.objects
        self.stats = context.stats
        self.device = torch.device(context.device)
        symmetries = [rotations_with_identity(c.symmetries) for c in self.objects.classes]
        self.model = TwoStagePPN(config, symmetries).to(self.device)
        self.channels_last = CPU_CHANNELS_LAST and self.device.type == "cpu"
        if self.channels_last:
            self.model.to(memory_format=torch.channels_last)
        self._bare_model = self.model
        self._table = torch.from_numpy(self.objects.lookup_table())
        self._diameters = torch.tensor([c.diameter for c in self.objects.classes], dtype=torch.float32)
        self.pool = CropPool(config.pool_images, config.min_crop_visib)
        self._generator = torch.Generator().manual_seed(int(getattr(self.settings, "seed", 0)) + 7919)
        self.errors = (JITTER_START / math.sqrt(math.pi / 2),) * 2  # running mean abs centre / log-size error

    @property
    def label(self) -> str:
        return f"PPN two-stage {self.cfg.name}"

    @property
    def config(self) -> dict[str, Any]:
        return dataclasses.asdict(self.cfg)

    @property
    def input_size(self) -> int:
        return self.cfg.input_size

    @property
    def chance_levels(self) -> dict[str, float]:
        """The logged terms of a network that knows nothing (dashed in RUN/learning_curve.png).

        "class": ln C (cross-entropy over C uniform classes; none for one class), "rot": ln(anchors)
        (uniform logits against a soft target that sums to 1), "recall_p99": 0.01.
        """
        out = {"rot": math.log(self.cfg.anchor_count), "recall_p99": 0.01}
        if self.cfg.num_classes > 1:
            out["class"] = math.log(self.cfg.num_classes)
        return out

    @property
    def jitter(self) -> tuple[float, float]:
        """The training crops' noise widths (centre in apparent sizes, log size) from stage 1's errors."""
        return jitter_from_errors(*self.errors)

    def parameter_groups(self) -> list[ParameterGroup]:
        return [ParameterGroup("ppn", tuple(self._bare_model.parameters()))]

    def sample_hook(self, train: bool) -> None:
        return None

    def initialise_new_run(self) -> None:
        return None

    def _classes(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, M) class indices (0 for padding) and their diameters, metres."""
        valid = batch.valid
        ids = torch.where(valid, batch.obj_ids, torch.zeros_like(batch.obj_ids))
        if bool(valid.any()):
            unknown = set(ids[valid].tolist()) - set(self.objects.obj_ids)
            if unknown:
                raise ValueError(f"instances of obj_ids {sorted(unknown)}, for which the run has no class")
        classes = torch.where(valid, self._table[ids], torch.zeros_like(ids))
        return classes, self._diameters[classes]

    def targets(self, batch: Batch) -> GridTargets:
        _, diameters = self._classes(batch)
        return objectness_targets(
            batch.K, batch.t, diameters, batch.valid, batch.visib_fract, self.input_size, self.cfg.grid
        )

    def _layout(self, images: torch.Tensor) -> torch.Tensor:
        return images.contiguous(memory_format=torch.channels_last) if self.channels_last else images

    def _training_crops(self, step: StepInfo) -> tuple[torch.Tensor, Any, CropSpec] | None:
        """Crops drawn from the pool (module docstring): (crops, the PoolSample, where they were cut)."""
        sample = self.pool.sample(self.cfg.crops_per_step, self._generator)
        if sample is None:
            return None
        n = len(sample.classes)
        sigma_c, sigma_s = self.jitter
        # Each crop's noise is scaled by a uniform draw in [0, 1]: crops from near the truth (what the
        # class needs to be learned at all) up to stage 1's full measured error (what it meets at test).
        noise = torch.randn(n, 3, generator=self._generator) * torch.rand(n, 1, generator=self._generator)
        uv = sample.uv + sigma_c * sample.size[:, None] * noise[:, :2]
        size = sample.size * (sigma_s * noise[:, 2]).exp()
        if step.step >= self.cfg.own_crops_after * step.planned_steps:
            side = CROP_MARGIN * sample.size
            near = ((sample.pred_uv - sample.uv).abs().max(dim=1).values < OWN_CROP_MAX[0] * side) & (
                (sample.pred_size / sample.size).log().abs() < OWN_CROP_MAX[1]
            )
            own = near & (torch.rand(n, generator=self._generator) < 0.5)
            uv = torch.where(own[:, None], sample.pred_uv, uv)
            size = torch.where(own, sample.pred_size, size)
        roll = None
        if self.cfg.crop_roll_deg > 0:
            roll = (2 * torch.rand(n, generator=self._generator) - 1) * math.radians(self.cfg.crop_roll_deg)
        spec = CropSpec(sample.image_index, sample.K, uv, size, roll)
        crops, _ = spec.cut(sample.images, self.cfg.crop_size)
        return crops.to(self.device), sample, spec

    def loss_terms(self, batch: Batch, targets: GridTargets, step: StepInfo) -> dict[str, torch.Tensor]:
        images = self._layout(batch.image.to(self.device, non_blocking=True))
        drawn = self._training_crops(step)
        crops = None if drawn is None else self._layout(drawn[0])
        outputs = self.model(images, crops=crops)
        grid_targets = GridTargets(*(v.to(self.device) for v in dataclasses.astuple(targets)))
        terms = objectness_losses(outputs["grid"], grid_targets)
        zero = outputs["grid"].sum() * 0.0
        if drawn is None:
            for key in ("class", "rot", "residual"):
                terms[key] = zero
        else:
            _, sample, spec = drawn
            classes = sample.classes.to(self.device)
            R_allo = spec.allocentric(sample.R).to(self.device)
            terms["class"] = F.cross_entropy(outputs["class_logits"], classes)
            rot_logits = outputs["rot_logits"][torch.arange(len(classes), device=self.device), classes]
            terms["rot"] = self._crop_net.loss_from_logits(rot_logits, classes, R_allo)
            residual_target = spec.residual_targets(sample.uv, sample.size).to(self.device)
            terms["residual"] = (outputs["residual"] - residual_target).abs().sum(dim=1).mean()
        cfg = self.cfg
        terms["total"] = (
            terms["objectness"]
            + terms["offset"]
            + terms["size"]
            + cfg.class_weight * terms["class"]
            + cfg.rot_weight * terms["rot"]
            + cfg.residual_weight * terms["residual"]
        )
        terms.update(assignment_recall(outputs["grid"].detach()[:, 0].float().cpu(), targets, cfg.detection_threshold))
        self._after_step(batch, outputs["grid"].detach(), targets)
        terms["jitter_centre"], terms["jitter_size"] = (torch.tensor(v) for v in self.jitter)
        return terms

    @property
    def _crop_net(self) -> Any:
        return self._bare_model.crop_net

    def _after_step(self, batch: Batch, grid_out: torch.Tensor, targets: GridTargets) -> None:
        """Measure stage 1 at the instances' centre cells, then put the batch into the pool."""
        poses = decode_grid(grid_out.float().cpu(), self.input_size)
        B, S, _ = poses.score.shape
        cell = targets.centre_cell.clamp_min(0)
        pred_uv = poses.centre.reshape(B, S * S, 2).gather(1, cell[..., None].expand(-1, -1, 2))
        pred_size = poses.size.reshape(B, S * S).gather(1, cell)
        eligible = targets.centre_cell >= 0
        # The noise widths are for the crops stage 2 trains on, so they are measured on those instances
        # only: a mostly hidden one's errors (its centre cell sees little of it) are no crop's.
        visib = batch.visib_fract
        measured = eligible & (torch.isnan(visib) | (visib >= self.cfg.min_crop_visib))
        if bool(measured.any()):
            centre_err = ((pred_uv - targets.uv).norm(dim=-1) / targets.size)[measured].mean().item() / math.sqrt(2)
            size_err = (pred_size / targets.size).log().abs()[measured].mean().item()
            m = ERROR_MOMENTUM
            self.errors = (m * self.errors[0] + (1 - m) * centre_err, m * self.errors[1] + (1 - m) * size_err)
        classes, _ = self._classes(batch)
        self.pool.add(
            batch.image,
            batch.K,
            classes,
            batch.R,
            batch.t,
            eligible,
            batch.visib_fract,
            targets.uv,
            targets.size,
            pred_uv,
            pred_size,
        )

    def log_values(self, terms: Mapping[str, float]) -> dict[str, float]:
        return {k: terms[k] for k in self.log_fields}

    def _stage2(self, images: torch.Tensor, spec: CropSpec) -> dict[str, torch.Tensor]:
        """CropNet.outputs (float32, on the CPU) of crops cut from `images` (on the model's device) at `spec` (CPU)."""
        d = self.device
        on_device = CropSpec(spec.image_index.to(d), spec.K.to(d), spec.uv.to(d), spec.size.to(d))
        crops, _ = on_device.cut(images.to(d), self.cfg.crop_size)
        return {k: v.float().cpu() for k, v in self._crop_net.outputs(self._layout(crops)).items()}

    @torch.no_grad()
    def predict(self, images: torch.Tensor, K: torch.Tensor) -> Prediction:
        """Detections of (B, 3, N, N) images with (B, 3, 3) input intrinsics (module docstring)."""
        images = images.to(self.device)
        K = K.float()
        grid = decode_grid(self.model(self._layout(images))["grid"].float().cpu(), self.input_size)
        props = proposals(grid, self.cfg.detection_threshold)
        detections: list[list[Detection]] = [[] for _ in props]
        flat = [(b, i) for b, p in enumerate(props) for i in range(len(p.score))]
        if flat:
            index = torch.tensor([b for b, _ in flat])
            spec = CropSpec(
                index,
                K[index],
                torch.stack([props[b].centre[i] for b, i in flat]),
                torch.stack([props[b].size[i] for b, i in flat]),
            )
            out = self._stage2(images, spec)
            p_class = out["class_logits"].softmax(dim=1)
            conf, classes = p_class.max(dim=1)
            rot_logits = out["rot_logits"][torch.arange(len(flat)), classes]
            R_allo = self._crop_net.decode(rot_logits.to(self.device)).float().cpu()
            R = ray_rotation(spec.K.double(), spec.uv.double()).float() @ R_allo
            uv, size = spec.apply_residual(out["residual"])
            t = translation_from_centre(spec.K, uv, size, self._diameters[classes])
            S = self.cfg.grid
            for n, (b, i) in enumerate(flat):
                cell = int(props[b].cell[i])
                score = float(props[b].score[i]) * float(conf[n])
                detections[b].append(Detection(int(classes[n]), score, R[n], t[n], (cell % S, cell // S)))
            for dets in detections:
                dets.sort(key=lambda d: -d.confidence)
        return Prediction(detections=detections, raw=TwoStageRaw(images, K, grid))

    @torch.no_grad()
    def predicted_classes(
        self, prediction: Prediction, index: int, K: torch.Tensor, translations: Sequence[np.ndarray]
    ) -> list[int] | None:
        """The crop network's class at each instance's true centre, cropped at stage 1's size there."""
        if not translations:
            return []
        raw: TwoStageRaw = prediction.raw
        K = K.float()
        t = torch.as_tensor(np.stack(translations), dtype=torch.float32)
        uvw = t @ K.T
        uv = uvw[:, :2] / uvw[:, 2:].clamp_min(1e-6)
        S = self.cfg.grid
        cell_px = self.input_size / S
        g = ((uv + 0.5) / cell_px).floor().clamp(0, S - 1).long()
        size = raw.grid.size[index][g[:, 1], g[:, 0]]
        n = len(t)
        spec = CropSpec(torch.full((n,), index, dtype=torch.long), K.expand(n, 3, 3), uv, size)
        return self._stage2(raw.images, spec)["class_logits"].argmax(dim=1).tolist()

    def state_dict(self) -> dict[str, Any]:
        return self.model.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state)

    def load_weights(self, path: str | Path) -> str:
        return load_state_dict_file(
            self._bare_model,
            path,
            label=f"two-stage PPN {self.cfg.name!r} (num_classes={self.cfg.num_classes})",
            fix="It was probably trained with another --size or number of classes; pass the same ones",
            not_weights_hint="give a state dict saved with torch.save",
        )

    def diagnostics(self, loader: Any, max_images: int | None = None) -> dict[str, Any]:
        """Evaluation diagnostics (train.ppn.two_stage_diagnostics.crop_diagnostics), for train.run.evaluate_run."""
        from train.ppn.two_stage_diagnostics import crop_diagnostics

        return crop_diagnostics(self, loader, max_images)


def assignment_recall(logits: torch.Tensor, targets: GridTargets, threshold: float) -> dict[str, torch.Tensor]:
    """Stage 1 at the assignment level, from a batch's (B, S, S) objectness logits (no gradient).

    "recall_p99": the share of the instances (those with a centre cell) whose centre cell scores
    above the 99th percentile of the empty cells (neither positive nor ignored): whether the
    detector ranks objects above background, whatever its calibration. "recall_threshold": the
    share whose centre cell passes the detection threshold. Both NaN-free: 0 without instances.
    """
    score = logits.sigmoid()
    B, S, _ = score.shape
    empty = (targets.objectness < 0.5) & (targets.weight > 0)
    cells = targets.centre_cell
    mine = cells >= 0
    if not bool(mine.any()):
        return {"recall_p99": torch.tensor(0.0), "recall_threshold": torch.tensor(0.0)}
    at_centre = score.reshape(B, S * S).gather(1, cells.clamp_min(0))[mine]
    p99 = torch.quantile(score[empty], 0.99) if bool(empty.any()) else torch.tensor(0.0)
    return {
        "recall_p99": (at_centre > p99).float().mean(),
        "recall_threshold": (at_centre > threshold).float().mean(),
    }
