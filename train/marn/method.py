"""MARN as a training method: the refiner (train.marn.network) trained on perturbed ground truth.

Wiring only; the pieces are the existing ones:

    config   run.json "method_config" = the fields of train.marn.network.MARNConfig (the
             architecture: settings.config names the size, "tiny" or "full"; "variant" v1..v4 the
             ablation) and of MARNOptions below (the pose update, the crop window, the samples,
             the loss weights, FlowNetS's frozen epochs)
    samples  train.marn.refine_samples.RefineSamples as the loaders' sample hook: ground-truth poses
             perturbed by 5-45 degrees and 0-1 diameter, each rendered, in the DataLoader workers;
             images as stored (input_size None: no resize, so the crops keep square pixels)
    loss     gamma L_ref + kappa L_orth (method 3.4.3, (gamma, kappa) = (0.1, 0.01)): L_ref the mean
             model-point distance after one update (train.ppn.losses.model_point_distance, PPN's term; ADD-S for
             symmetric classes), in millimetres, L_orth = ||A^T A - I|| over the attention maps
             (train.marn.network.orthogonality_loss; variants v3, v4)
    schedule FlowNetS frozen for the first `flow_freeze_epochs` epochs (the method: 2), then trained
    log      "ref_mm" (L_ref), "orth" (L_orth), "start_mm" (the same distance before the update)
    predict  none: MARN refines given poses. train.run.refine_eval scores it on perturbed
             ground truth (`python -m train eval --run RUN --refine K`)

L_ref is taken in millimetres so that gamma L_ref is on the scale of PPN's L_pose (also mm), as
the method's weights assume one total (train e2e); alone, Adam makes the scale immaterial.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.backbones.weights import load_state_dict_file
from train.data.batch import Batch
from train.marn.crop_window import WINDOWS
from train.marn.network import MARN, MARN_CONFIGS, MARNConfig, marn_config, orthogonality_loss
from train.marn.pose_update import POSE_UPDATE_MODES, apply_pose_delta
from train.marn.refine_samples import (
    MIN_VISIB,
    ROTATION_RANGE_DEG,
    SHIFT_RANGE_DIAMETERS,
    RefineRows,
    RefineSamples,
    refine_rows,
)
from train.marn.refiner import RefineCrops, refine, refinement_crops, render_crops
from train.method import MethodContext, MethodSpec, ParameterGroup, Prediction, StepInfo, changed_options
from train.ppn.losses import class_loss_points, model_point_distance

__all__ = ["OPTION_KEYS", "SPEC", "MARNMethod", "MARNOptions", "config_changes", "split_config"]

MM_PER_M = 1000.0


@dataclass(frozen=True)
class MARNOptions:
    """How MARN is trained (module docstring).

    Attributes:
        update: the pose update, "deepim" (default: DeepIM's disentangled v_x, v_y, log depth
            ratio) or "plain" (the method's literal c + delta c, t_z + delta t_z), train.marn.pose_update.
        window: the crop window, "zoom" (default: the projected box with margin, DeepIM/CosyPose)
            or "fixed" (the method's 256 px window of the image), train.marn.crop_window.
        crops_per_image: the most training crops taken from one image.
        spp: samples per pixel of the crop renders.
        rotation_deg, shift: the perturbation ranges (degrees; diameters), train.marn.refine_samples.
        min_visib: instances less visible than this give no crop.
        gamma, kappa: the weights of L_ref and L_orth (the method's 0.1, 0.01).
        flow_freeze_epochs: FlowNetS's parameters are frozen for this many epochs (the method's 2).

    Raises:
        ValueError: a value out of range, naming the field.
    """

    update: str = "deepim"
    window: str = "zoom"
    crops_per_image: int = 4
    spp: int = 4
    rotation_deg: tuple[float, float] = ROTATION_RANGE_DEG
    shift: tuple[float, float] = SHIFT_RANGE_DIAMETERS
    min_visib: float = MIN_VISIB
    gamma: float = 0.1
    kappa: float = 0.01
    flow_freeze_epochs: int = 2

    def __post_init__(self) -> None:
        if self.update not in POSE_UPDATE_MODES:
            raise ValueError(f"MARN update must be one of {list(POSE_UPDATE_MODES)}, got {self.update!r}")
        if self.window not in WINDOWS:
            raise ValueError(f"MARN window must be one of {list(WINDOWS)}, got {self.window!r}")
        for name in ("crops_per_image", "spp"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"MARN {name} must be an int >= 1, got {value!r}")
        if not isinstance(self.flow_freeze_epochs, int) or self.flow_freeze_epochs < 0:
            raise ValueError(f"MARN flow_freeze_epochs must be an int >= 0, got {self.flow_freeze_epochs!r}")
        for name in ("rotation_deg", "shift"):
            value = tuple(getattr(self, name))
            if len(value) != 2 or not all(_number(v) for v in value) or not 0 <= value[0] <= value[1]:
                raise ValueError(f"MARN {name} must be a range [low, high] with 0 <= low <= high, got {value!r}")
            object.__setattr__(self, name, (float(value[0]), float(value[1])))
        for name in ("min_visib", "gamma", "kappa"):
            if not _number(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"MARN {name} must be a finite number >= 0, got {getattr(self, name)!r}")


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


# The method_config keys a new run may set (method_options); the rest come from the named size.
OPTION_KEYS = ("variant", "crop_size", *(f.name for f in dataclasses.fields(MARNOptions)))


def split_config(config: Mapping[str, Any]) -> tuple[MARNConfig, MARNOptions]:
    """A method_config -> the architecture and the training options (missing option keys: defaults).

    Raises:
        ValueError: a key neither knows, naming it, or a bad value.
    """
    arch_keys = {f.name for f in dataclasses.fields(MARNConfig)}
    option_keys = {f.name for f in dataclasses.fields(MARNOptions)}
    unknown = sorted(set(config) - arch_keys - option_keys)
    if unknown:
        raise ValueError(
            f"MARN method_config: unknown keys {unknown} (known: {sorted(arch_keys | option_keys)}); "
            "was the run written by a newer version?"
        )
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k in option_keys}
    return MARNConfig(**{k: v for k, v in config.items() if k in arch_keys}), MARNOptions(**options)


def _config_dict(arch: MARNConfig, options: MARNOptions) -> dict[str, Any]:
    out = {**dataclasses.asdict(arch), **dataclasses.asdict(options)}
    for key in ("rotation_deg", "shift"):
        out[key] = list(out[key])
    return out


def config_changes(stored: Mapping[str, Any], options: Mapping[str, Any]) -> list[str]:
    """One "key: stored -> asked" per option in `options` (OPTION_KEYS; None: not asked) that differs
    from a run's stored method_config (read with defaults for missing keys)."""
    return changed_options(_config_dict(*split_config(stored)), options)


class MARNMethod:
    """The MARN method (module docstring); satisfies train.method.Method.

    Args:
        config: the architecture. options: how it trains.
        context: settings, classes, device and the models folder the renders read.

    Raises:
        ValueError: no models folder in the context.
    """

    name = "marn"
    detects = False
    log_fields = ("ref_mm", "start_mm", "orth")
    input_size = None

    def __init__(self, config: MARNConfig, options: MARNOptions, context: MethodContext):
        if context.models_dir is None:
            raise ValueError("MARN renders its crops: the method context needs the models folder (models_dir)")
        self.marn_config = config
        self.options = options
        self.settings = context.settings
        self.objects = context.objects
        self.models_dir = str(context.models_dir)
        self.device = torch.device(context.device)
        self.model = MARN(config).to(self.device)
        self._bare_model = self.model

    @property
    def label(self) -> str:
        return f"MARN {self.marn_config.name} {self.marn_config.variant}"

    @property
    def config(self) -> dict[str, Any]:
        return _config_dict(self.marn_config, self.options)

    def samples(self, rotation_deg: tuple[float, float] | None = None, shift: tuple[float, float] | None = None):
        """The RefineSamples hook of this run's crops (optionally other perturbation ranges)."""
        o = self.options
        return RefineSamples(
            self.models_dir,
            self.objects.obj_ids,
            np.stack([c.box_corners for c in self.objects.classes]),
            np.array([c.diameter for c in self.objects.classes]),
            self.marn_config.crop_size,
            o.window,
            o.crops_per_image,
            o.spp,
            rotation_deg=o.rotation_deg if rotation_deg is None else rotation_deg,
            shift=o.shift if shift is None else shift,
            min_visib=o.min_visib,
        )

    def initialise_new_run(self) -> None:
        return None

    def sample_hook(self, train: bool) -> RefineSamples:
        return self.samples()

    def parameter_groups(self) -> list[ParameterGroup]:
        return [ParameterGroup("marn", tuple(self._bare_model.parameters()))]

    @cached_property
    def _loss_points(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, n, 3) model points and (C,) symmetric flags, as PPN's L_pose reads them."""
        return class_loss_points(self.objects, self.settings.loss_points, self.settings.seed, self.device)

    def targets(self, batch: Batch) -> None:
        return None  # the sample hook's crops (Batch.extras, `rows`) are the targets

    def rows(self, batch: Batch) -> RefineRows:
        """The batch's real crop rows, flattened over images, on the method's device (refine_samples.refine_rows)."""
        return refine_rows(batch, self.device)

    def loss_terms(self, batch: Batch, targets: None, step: StepInfo) -> dict[str, torch.Tensor]:
        """gamma L_ref + kappa L_orth of one update from the batch's perturbed poses (module docstring)."""
        self._bare_model.set_flow_trainable(step.epoch >= self.options.flow_freeze_epochs)
        rows = self.rows(batch)
        if len(rows) == 0:  # no visible instance in the batch: a zero loss that still backpropagates
            zero = sum(p.sum() for p in self.model.parameters() if p.requires_grad) * 0.0
            return {"total": zero, "ref": zero.detach(), "start": zero.detach(), "orth": zero.detach()}
        cls = rows.classes
        ref, orth = self.update_loss(rows.crops, rows.K, cls, rows.R0, rows.t0, rows.R, rows.t)
        points, symmetric = self._loss_points
        with torch.no_grad():
            distance = model_point_distance(rows.R0, rows.t0, rows.R, rows.t, points[cls], symmetric[cls])
            start = MM_PER_M * distance.mean()
        total = self.options.gamma * ref + self.options.kappa * orth
        return {"total": total, "ref": ref, "start": start, "orth": orth}

    def update_loss(
        self,
        crops: RefineCrops,
        K: torch.Tensor,
        classes: torch.Tensor,
        R0: torch.Tensor,
        t0: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(L_ref in mm, L_orth) of one update from (R0, t0) with these crops (0 for L_orth without attention)."""
        out = self.model(crops.image.to(self.device), crops.render.to(self.device))
        R, t = apply_pose_delta(R0, t0, out["delta_quat"], out["delta_t"], K, self.options.update, crop_side=crops.side)
        points, symmetric = self._loss_points
        ref = MM_PER_M * model_point_distance(R, t, R_gt, t_gt, points[classes], symmetric[classes]).mean()
        orth = orthogonality_loss(out["attention"]) if out["attention"] is not None else ref.new_zeros(())
        return ref, orth

    def log_values(self, terms: Mapping[str, float]) -> dict[str, float]:
        return {"ref_mm": terms["ref"], "start_mm": terms["start"], "orth": terms["orth"]}

    def crops(
        self,
        images: torch.Tensor,
        image_index: torch.Tensor,
        K: torch.Tensor,
        classes: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        render_many: Any,
    ) -> RefineCrops:
        """The masked image crops and the renders at B estimates (train.marn.refiner.refinement_crops).

        Args: as `refine`.
        """
        ids = [self.objects.obj_ids[int(c)] for c in classes]
        corners = torch.from_numpy(np.stack([self.objects.classes[int(c)].box_corners for c in classes]))

        def render(windows: Any) -> torch.Tensor:
            return render_crops(render_many, self.models_dir, ids, R, t, windows)

        return refinement_crops(
            images, image_index, K, R, t, corners, self.marn_config.crop_size, self.options.window, render
        )

    def refine(
        self,
        images: torch.Tensor,
        image_index: torch.Tensor,
        K: torch.Tensor,
        classes: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        iterations: int,
        render_many: Any,
        first: RefineCrops | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Poses after 0..`iterations` refinement steps of B estimates (train.marn.refiner.refine), no gradient.

        Args:
            images: (N, 3, H, W) float in [0, 1]; image_index (B,) the image of each estimate.
            K: (B, 3, 3) image intrinsics. classes: (B,) class indices. R, t: (B, 3, 3), (B, 3) metres.
            render_many: a crop renderer's render_many (train.marn.crop_render).
            first: the crops at the initial poses when already rendered.
        """

        def crops_at(R_k: torch.Tensor, t_k: torch.Tensor) -> RefineCrops:
            return self.crops(images, image_index, K, classes, R_k, t_k, render_many)

        with torch.no_grad():
            poses = refine(
                self.model, crops_at, K.float(), R.float(), t.float(), iterations, self.options.update, first
            )
        return [(R_k.cpu(), t_k.cpu()) for R_k, t_k in poses]

    def refine_detections(
        self, images: torch.Tensor, K: torch.Tensor, detections: list[list[Any]], iterations: int, render_many: Any
    ) -> list[list[list[Any]]]:
        """Every image's detections after 0..`iterations` refinement steps: [iteration][image][detection].

        Args:
            images: (B, 3, H, W) float in [0, 1], the images the detections are in, as stored.
            K: (B, 3, 3) their intrinsics. detections: per image, train.method.Detection (R, t metres).
            iterations, render_many: as `refine`. Iteration 0 is `detections` itself.
        """
        flat = [(b, d) for b, dets in enumerate(detections) for d in dets]
        if not flat:
            return [detections for _ in range(iterations + 1)]
        index = torch.tensor([b for b, _ in flat])
        poses = self.refine(
            images, index, K[index].float(), torch.tensor([d.class_index for _, d in flat]),
            torch.stack([d.R for _, d in flat]), torch.stack([d.t for _, d in flat]), iterations, render_many,
        )  # fmt: skip
        out = []
        for R, t in poses:
            per_image: list[list[Any]] = [[] for _ in detections]
            for j, (b, d) in enumerate(flat):
                per_image[b].append(dataclasses.replace(d, R=R[j], t=t[j]))
            out.append(per_image)
        return out

    def predict(self, images: torch.Tensor, K: torch.Tensor) -> Prediction:
        raise NotImplementedError(
            "MARN refines given poses and detects nothing: evaluate it with `python -m train eval --run RUN "
            "--data DIR --refine K` (perturbed ground truth) or with a PPN run's detections"
        )

    def predicted_classes(
        self, prediction: Prediction, index: int, K: torch.Tensor, translations: Sequence[np.ndarray]
    ) -> None:
        return None

    def state_dict(self) -> dict[str, Any]:
        return self.model.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state)

    def load_weights(self, path: str | Path) -> str:
        """Initialise from a MARN state dict file (e.g. another run's checkpoint model)."""
        return load_state_dict_file(
            self.model, path, label="MARN", fix=f"give a state dict of MARN config {self.marn_config.name!r}"
        )


def _new_config(settings: Any, num_classes: int) -> dict[str, Any]:
    """The named size (settings.config) with the settings' method_options (train.run.run_folder.TrainSettings) applied.

    Raises:
        ValueError: an option key not in OPTION_KEYS, or a bad value.
    """
    options = dict(settings.method_options)
    unknown = sorted(set(options) - set(OPTION_KEYS))
    if unknown:
        raise ValueError(f"MARN options: unknown {unknown}; known: {list(OPTION_KEYS)}")
    options = {k: v for k, v in options.items() if v is not None}
    arch = marn_config(settings.config, options.pop("variant", "v4"))
    if "crop_size" in options:
        arch = dataclasses.replace(arch, crop_size=options.pop("crop_size"))
    return _config_dict(*split_config({**dataclasses.asdict(arch), **options}))


def _build(config: Mapping[str, Any], context: MethodContext) -> MARNMethod:
    arch, options = split_config(config)
    return MARNMethod(arch, options, context)


SPEC = MethodSpec(
    name="marn",
    summary="train (or resume) a Multi-Attentional Refinement Network on perturbed ground-truth poses",
    configs=tuple(MARN_CONFIGS),
    new_config=_new_config,
    input_size=lambda config: None,
    build=_build,
)
