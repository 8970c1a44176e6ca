"""PPN as a training method: the Pose Proposal Network (train.ppn.network) behind train.method.Method.

Wiring only; the pieces are the existing ones:

    config   run.json "method_config" = the fields of train.ppn.network.PPNConfig (the architecture:
             settings.config names the size, "tiny" or "full"; "input_size" and "rotation" may
             differ from the named size's) and of train.ppn.losses.PPNLossOptions ("pose_weights",
             "rot_loss_weight", "sym_early"); a key that is missing (an older run) takes its
             default, which is the behaviour before the key existed
    targets  train.ppn.targets.build_ppn_targets: per-cell, per-class grid targets
    loss     train.ppn.decode.decode_poses, then train.ppn.losses.ppn_loss (Eqs. 3.7-3.9) with
             settings.pose_loss, settings.loss_points model points per class, the options above
             (sym_early: every class's rotation part symmetric while step < sym_early * planned
             steps) and, in the schedule's late phase, lambda = 1 on every cell
    log      "pose_mm" (L_pose, millimetres) and "conf" (L_conf); "rot" (L_rot) when rot_loss_weight > 0
    predict  decode_poses + train.ppn.decode.detect (threshold settings.conf_threshold, per-class NMS);
             with rotation_head "crop" each detection's rotation is then the crop head's, from a crop
             around its predicted translation (train.ppn.crop_rotation)
    crop     rotation_head "crop" (ours): the crop head trains on crops around the true
             translations (jittered by CROP_JITTER), instances at least MIN_CROP_VISIB visible;
             its cross-entropy over rotation anchors is added to the total and logged as "crop_rot";
             with crop_schedule "constant" its parameters keep the base learning rate
             (parameter_groups) while the rest follow the run's cosine decay
    classify the class with the highest confidence at each instance's centre cell

A new run's options come from the CLI (`python -m train ppn --rotation 6d ...`): train.__main__
puts them in the settings' method_options (train.run.run_folder.TrainSettings: a dict of the keys
above, left out of run.json's "settings") and `new_config` reads them. A resumed run uses its
stored method_config.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.data.batch import Batch
from train.data.objects import ObjectSet, rotations_with_identity
from train.method import MethodContext, MethodSpec, ParameterGroup, Prediction, StepInfo, changed_options
from train.ppn.crop_rotation import crop_instances, egocentric_to_allocentric
from train.ppn.decode import PPNPoses, decode_poses, detect
from train.ppn.losses import PPNLossOptions, PPNLossWeights, class_loss_points, ppn_loss
from train.ppn.network import PPN, PPN_CONFIGS, PPNConfig, ppn_config
from train.ppn.targets import PPNTargets, build_ppn_targets, centre_cells
from train.ppn.two_stage import TwoStageMethod, read_config
from train.ppn.two_stage import new_config as two_stage_config

__all__ = [
    "OPTION_KEYS",
    "SPEC",
    "PPNMethod",
    "box_corners",
    "class_symmetry_rotations",
    "config_changes",
    "grid_rotation_trained",
    "predicted_classes_at_centres",
    "split_config",
    "sym_early_active",
]

# The method_config keys a new run may set (method_options); the rest come from the named size.
OPTION_KEYS = (
    "input_size",
    "rotation",
    "rotation_head",
    "crop_size",
    "crop_schedule",
    *(f.name for f in dataclasses.fields(PPNLossOptions)),
)
TWO_STAGE_SIZE = "cpu"  # the --size of the two-stage PPN (train.ppn.two_stage), the default without a GPU
# The grid PPN's options as `python -m train ppn` leaves them (crop_size, always filled in, and input_size,
# which the two-stage PPN takes too, are not among them); the size "cpu" refuses any other value.
GRID_OPTION_DEFAULTS = {
    "rotation": "quat",
    "rot_loss_weight": 0.0,
    "pose_weights": [1.0, 1.0],
    "sym_early": 0.0,
    "rotation_head": "grid",
    "crop_schedule": None,
}
CROP_JITTER = 0.15  # training crops: centre moved by up to 15% of the side, side scaled by up to +-15%
MIN_CROP_VISIB = 0.1  # training crops: instances less visible than this are left out
# On a CPU the network and its input are in channels_last (NHWC): about 0.8x of the step time on
# AVX2 (BENCHMARKS.md, "Training step"); a pure layout change, the floats differ in the last bits.
# The GPU path is as it was. bench/train_step.py turns it off to measure against.
CPU_CHANNELS_LAST = True
# A new run's crop head keeps the base learning rate (PPNConfig.crop_schedule); a stored
# method_config without the key is a run from before it, on the run's schedule ("run").
NEW_RUN_CROP_SCHEDULE = "constant"


def box_corners(objects: ObjectSet) -> torch.Tensor:
    """(C, 8, 3) float32 bounding-box corners of the run's classes, metres."""
    return torch.stack([torch.from_numpy(c.box_corners) for c in objects.classes])


def predicted_classes_at_centres(
    conf: torch.Tensor, K: torch.Tensor, translations: Sequence[np.ndarray], input_size: int
) -> list[int]:
    """Class index with the highest confidence at each instance's centre cell.

    Args:
        conf: (C, S, S) one image's confidences. K: (3, 3) of the network input.
        translations: each instance's t (3,), metres. input_size: the input side, pixels.
    """
    S = conf.shape[-1]
    out = []
    for t in translations:
        cell, _ = centre_cells(K.double(), torch.as_tensor(t), input_size, S)
        gx, gy = int(cell[0]), int(cell[1])
        out.append(int(conf[:, gy, gx].argmax()))
    return out


def class_symmetry_rotations(objects: ObjectSet) -> torch.Tensor:
    """(C, S, 3, 3) float32: per class the identity, then its symmetry rotations, padded with identities.

    The rotation parts of train.data.objects.ObjectClass.symmetries (continuous symmetries discretised);
    a class without symmetries has the identity alone (and identities as padding).
    """
    per_class = [rotations_with_identity(c.symmetries) for c in objects.classes]
    n = max(len(r) for r in per_class)
    padded = [np.concatenate([r, np.broadcast_to(np.eye(3), (n - len(r), 3, 3))]) for r in per_class]
    return torch.from_numpy(np.stack(padded).astype(np.float32))


def grid_rotation_trained(options: PPNLossOptions, pose_loss: str) -> bool:
    """Whether the loss gives the grid rotation output any weight (else its decoder is skipped).

    False for the disentangled L_pose with w_R = 0 and no direct rotation term: the rotation part
    then enters the total times 0, so the grid rotation decoder (block A) gets no gradient and the
    method skips it in training (PPN.forward's `rotation`; the loss values are the same) and, with
    the crop head giving the detections' rotation, in prediction (NMS then projects the boxes with
    the identity rotation, where the untrained decoder gave a near-identity one).
    """
    return pose_loss == "coupled" or options.pose_weights[0] > 0 or options.rot_loss_weight > 0


def sym_early_active(step: StepInfo, fraction: float) -> bool:
    """Whether a step is in the symmetric-early phase: step < fraction * planned_steps (never for 0)."""
    return step.step < fraction * step.planned_steps


def split_config(config: Mapping[str, Any]) -> tuple[PPNConfig, PPNLossOptions]:
    """A method_config -> the architecture and the loss options (missing option keys: defaults).

    Raises:
        ValueError: a key neither knows, naming it, or a bad value (PPNConfig, PPNLossOptions).
    """
    arch_keys = {f.name for f in dataclasses.fields(PPNConfig)}
    loss_keys = {f.name for f in dataclasses.fields(PPNLossOptions)}
    unknown = sorted(set(config) - arch_keys - loss_keys)
    if unknown:
        raise ValueError(
            f"PPN method_config: unknown keys {unknown} (known: {sorted(arch_keys | loss_keys)}); "
            "was the run written by a newer version?"
        )
    loss = {k: v for k, v in config.items() if k in loss_keys}
    if isinstance(loss.get("pose_weights"), list):  # JSON has no tuples
        loss["pose_weights"] = tuple(loss["pose_weights"])
    return PPNConfig(**{k: v for k, v in config.items() if k in arch_keys}), PPNLossOptions(**loss)


def _config_dict(arch: PPNConfig, options: PPNLossOptions) -> dict[str, Any]:
    out = {**dataclasses.asdict(arch), **dataclasses.asdict(options)}
    out["pose_weights"] = list(out["pose_weights"])
    return out


def config_changes(stored: Mapping[str, Any], options: Mapping[str, Any]) -> list[str]:
    """One "key: stored -> asked" per option in `options` that differs from a run's stored method_config.

    `stored` is read with defaults for missing keys (split_config); `options` as for a new run
    (OPTION_KEYS; None means the stored value). A two-stage run (`is_two_stage`) takes only
    --input-size of them (the others are refused for it before a run starts), so only that is compared.
    """
    if is_two_stage(stored):
        return changed_options(
            {"input_size": read_config(stored).input_size}, {"input_size": options.get("input_size")}
        )
    asked = dict(options)
    if asked.get("pose_weights") is not None:
        asked["pose_weights"] = [float(w) for w in asked["pose_weights"]]
    return changed_options(_config_dict(*split_config(stored)), asked)


class PPNMethod:
    """The PPN method (module docstring); satisfies train.method.Method.

    Args:
        config: the architecture (num_classes = the run's classes).
        context: settings, classes, pose statistics (depth_ref, focal_ref) and device.
        model: a module with PPN's raw outputs (train.ppn.network.PPN.forward); default: a new
            PPN(config), initialised from torch's global generator.
        options: the loss options (train.ppn.losses.PPNLossOptions; default: none).

    Raises:
        ValueError: pose weights other than (1, 1) with settings.pose_loss "coupled".
    """

    name = "ppn"
    detects = True

    def __init__(
        self,
        config: PPNConfig,
        context: MethodContext,
        model: torch.nn.Module | None = None,
        options: PPNLossOptions | None = None,
    ):
        options = PPNLossOptions() if options is None else options
        self.ppn_config = config
        self.loss_options = options
        self.settings = context.settings
        if self.settings.pose_loss == "coupled" and options.pose_weights != (1.0, 1.0):
            raise ValueError(
                f"pose_weights {list(options.pose_weights)} need --pose-loss disentangled (coupled L_pose "
                "has no rotation and translation parts)"
            )
        self.log_fields = ("pose_mm", "conf", "rot") if options.rot_loss_weight > 0 else ("pose_mm", "conf")
        self.objects = context.objects
        self.crop = config.rotation_head == "crop"
        if self.crop:
            self.log_fields = (*self.log_fields, "crop_rot")
        self.stats = context.stats
        self.device = torch.device(context.device)
        if model is None:
            symmetries = [rotations_with_identity(c.symmetries) for c in self.objects.classes] if self.crop else None
            model = PPN(config, rotation_symmetries=symmetries)
        self.model = model.to(self.device)
        self.channels_last = CPU_CHANNELS_LAST and self.device.type == "cpu" and isinstance(model, PPN)
        if self.channels_last:
            self.model.to(memory_format=torch.channels_last)
        self._bare_model = self.model
        # A PPN whose grid rotation has loss weight 0 skips its rotation decoder (grid_rotation_trained);
        # frozen, it gets no gradient, no Adam update and is not one of DDP's parameters.
        trained = grid_rotation_trained(options, self.settings.pose_loss)
        self._skip_grid_rotation = isinstance(model, PPN) and not trained
        if self._skip_grid_rotation:
            model.rotation.requires_grad_(False)
        self._diameters = torch.tensor([c.diameter for c in self.objects.classes], dtype=torch.float32)
        self.loss_weights = PPNLossWeights()
        self.conf_threshold = float(self.settings.conf_threshold)
        self._table = torch.from_numpy(self.objects.lookup_table())
        self._corners = box_corners(self.objects)

    @property
    def label(self) -> str:
        return f"PPN {self.ppn_config.name}"

    @property
    def config(self) -> dict[str, Any]:
        return _config_dict(self.ppn_config, self.loss_options)

    @property
    def input_size(self) -> int:
        return self.ppn_config.input_size

    @cached_property
    def _loss_points(self) -> tuple[torch.Tensor, torch.Tensor]:
        return class_loss_points(self.objects, self.settings.loss_points, self.settings.seed, self.device)

    @cached_property
    def _symmetries(self) -> torch.Tensor:
        return class_symmetry_rotations(self.objects).to(self.device)

    def parameter_groups(self) -> list[ParameterGroup]:
        """One group on the run's schedule; with crop_schedule "constant" the crop head in a second.

        One group otherwise, so that checkpoints written before the key existed still resume.
        """
        if not (self.crop and self.ppn_config.crop_schedule == "constant"):
            return [ParameterGroup("ppn", tuple(self._bare_model.parameters()))]
        head = tuple(self._crop_head.parameters())
        ids = {id(p) for p in head}
        rest = tuple(p for p in self._bare_model.parameters() if id(p) not in ids)
        return [ParameterGroup("ppn", rest), ParameterGroup("crop_head", head, "constant")]

    def sample_hook(self, train: bool) -> None:
        return None

    def initialise_new_run(self) -> None:
        return None

    def targets(self, batch: Batch) -> PPNTargets:
        cfg = self.ppn_config
        return build_ppn_targets(batch, self._table, len(self.objects), cfg.input_size, cfg.grid)

    def loss_terms(self, batch: Batch, targets: PPNTargets, step: StepInfo) -> dict[str, torch.Tensor]:
        """ppn_loss of the batch: {"total", "pose" (mm), "conf"}; "rot" if rot_loss_weight > 0; "crop_rot" (crop head).

        The crop head runs inside the model's forward (PPN.forward's crops), so under
        DistributedDataParallel its gradients are reduced with the rest.
        """
        images = self._layout(batch.image.to(self.device, non_blocking=True))
        K = batch.K.to(self.device)
        if self.crop:
            crops, classes, R_allo, weight = self._training_crops(images, K, batch)
            outputs = self.model(images, crops=crops, crop_classes=classes, **self._rotation_kwargs(True))
        else:
            outputs = self.model(images, **self._rotation_kwargs(True))
        poses = decode_poses(outputs, K, self.input_size, self.stats.depth_ref, self.stats.focal_ref)
        points, symmetric = self._loss_points
        options = self.loss_options
        terms = ppn_loss(
            poses,
            targets,
            points,
            symmetric,
            self.loss_weights,
            late=step.late,
            mode=self.settings.pose_loss,
            options=options,
            all_symmetric=sym_early_active(step, options.sym_early),
            class_symmetries=self._symmetries if options.rot_loss_weight > 0 else None,
        )
        if self.crop:
            terms["crop_rot"] = weight * self._crop_head.loss_from_logits(outputs["crop_logits"], classes, R_allo)
            terms["total"] = terms["total"] + terms["crop_rot"]
        return terms

    def _layout(self, images: torch.Tensor) -> torch.Tensor:
        """The network input in the model's memory layout (CPU_CHANNELS_LAST)."""
        return images.contiguous(memory_format=torch.channels_last) if self.channels_last else images

    def _rotation_kwargs(self, training: bool) -> dict[str, bool]:
        """The model's `rotation=False` where its grid rotation decoder is skipped (grid_rotation_trained).

        In training whenever its loss weight is 0; in prediction only when the crop head gives the
        detections' rotation (a grid head's detections still read the grid rotation, trained or not).
        """
        if self._skip_grid_rotation and (training or self.crop):
            return {"rotation": False}
        return {}

    @property
    def _crop_head(self) -> Any:
        """The CropRotationHead of the bare model (also within a training step, when method.model is DDP's wrapper)."""
        return self._bare_model.crop_rotation

    def _training_crops(
        self, images: torch.Tensor, K: torch.Tensor, batch: Batch
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
        """Crops of the batch's visible instances at their true translations, jittered (module docstring).

        Returns crops, their class indices, their true allocentric rotations and the loss weight: 1,
        or 0 for a batch without a visible instance, which gets one blank crop so that every
        parameter still takes part in the step (DistributedDataParallel needs that).
        """
        valid = batch.valid.to(self.device)
        t = batch.t.to(self.device)
        keep = valid & (t[..., 2] > 0)
        keep &= ~(batch.visib_fract.to(self.device) < MIN_CROP_VISIB)  # NaN (no gt_info) counts as visible
        b, m = keep.nonzero(as_tuple=True)
        size = self.ppn_config.crop_size
        if len(b) == 0:
            blank = torch.zeros(1, 3, size, size, device=self.device)
            return (
                blank,
                torch.zeros(1, dtype=torch.long, device=self.device),
                torch.eye(3, device=self.device)[None],
                0.0,
            )
        classes = self._table.to(self.device)[batch.obj_ids.to(self.device)[b, m]]
        diameters = self._diameters.to(self.device)[classes]
        crops, R_ray = crop_instances(images, b, K[b], t[b, m], diameters, size, jitter=CROP_JITTER)
        R_allo = egocentric_to_allocentric(batch.R.to(self.device)[b, m], R_ray)
        return crops, classes, R_allo, 1.0

    def _crop_rotations(self, images: torch.Tensor, K: torch.Tensor, detections: list[list[Any]]) -> list[list[Any]]:
        """Detections with their rotation replaced by the crop head's, cropped at their own translation."""
        flat = [(b, d) for b, dets in enumerate(detections) for d in dets]
        if not flat:
            return detections
        b = torch.tensor([i for i, _ in flat], device=self.device)
        classes = torch.tensor([d.class_index for _, d in flat], device=self.device)
        t = torch.stack([d.t for _, d in flat]).to(self.device, torch.float32)
        crops, R_ray = crop_instances(
            images,
            b,
            K.to(self.device, torch.float32)[b],
            t,
            self._diameters.to(self.device)[classes],
            self.ppn_config.crop_size,
        )
        R = self._crop_head.rotation(crops, classes, R_ray).float().cpu()
        out: list[list[Any]] = [[] for _ in detections]
        for i, (j, d) in enumerate(flat):
            out[j].append(dataclasses.replace(d, R=R[i]))
        return out

    def log_values(self, terms: Mapping[str, float]) -> dict[str, float]:
        values = {"pose_mm": terms["pose"], "conf": terms["conf"]}
        for key in ("rot", "crop_rot"):
            if key in self.log_fields:
                values[key] = terms[key]
        return values

    @torch.no_grad()
    def predict(self, images: torch.Tensor, K: torch.Tensor) -> Prediction:
        """One PPN pass: each image's detections; `raw` is every cell's pose (PPNPoses, float32 on the CPU).

        Args:
            images: (B, 3, N, N) at the input size. K: (B, 3, 3) of the input.
        """
        size = images.shape[-1]
        out = self.model(self._layout(images.to(self.device)), **self._rotation_kwargs(False))
        poses = decode_poses(out, K.to(self.device), size, self.stats.depth_ref, self.stats.focal_ref)
        poses = PPNPoses(*(v.float().cpu() for v in (poses.conf, poses.R, poses.t, poses.centre)))
        detections = detect(poses, K, self._corners, self.conf_threshold)
        if self.crop:
            detections = self._crop_rotations(images.to(self.device), K, detections)
        return Prediction(detections=detections, raw=poses)

    def predicted_classes(
        self, prediction: Prediction, index: int, K: torch.Tensor, translations: Sequence[np.ndarray]
    ) -> list[int] | None:
        return predicted_classes_at_centres(prediction.raw.conf[index], K, translations, self.input_size)

    def state_dict(self) -> dict[str, Any]:
        return self.model.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state)

    def load_weights(self, path: str | Path) -> str:
        return self.model.load_weights(path)


def _new_config(settings: Any, num_classes: int) -> dict[str, Any]:
    """The named size's config with the settings' method_options (module docstring) applied.

    The size "cpu" is the two-stage PPN (train.ppn.two_stage), which takes only --input-size.

    Raises:
        ValueError: an option key not in OPTION_KEYS, or a bad value; an option of the grid PPN with
            the size "cpu".
    """
    options = dict(settings.method_options)
    unknown = sorted(set(options) - set(OPTION_KEYS))
    if unknown:
        raise ValueError(f"PPN options: unknown {unknown}; known: {list(OPTION_KEYS)}")
    if settings.config == TWO_STAGE_SIZE:
        _refuse_grid_options(options)
        return two_stage_config(settings, num_classes, input_size=options.get("input_size"))
    if options.get("input_size") is None:
        options.pop("input_size", None)
    if options.get("crop_schedule") is None:  # a new run's default; stored configs without it: "run"
        options["crop_schedule"] = NEW_RUN_CROP_SCHEDULE
    config = {**dataclasses.asdict(ppn_config(settings.config, num_classes)), **options}
    return _config_dict(*split_config(config))


def _refuse_grid_options(options: Mapping[str, Any]) -> None:
    """ValueError naming the grid PPN's options that were set to other than the CLI's defaults."""
    changed = sorted(
        k for k, v in options.items() if k in GRID_OPTION_DEFAULTS and _plain(v) != GRID_OPTION_DEFAULTS[k]
    )
    if changed:
        flags = ", ".join("--" + k.replace("_", "-") for k in changed)
        raise ValueError(
            f"{flags}: options of the grid PPN (--size tiny or full); the size {TWO_STAGE_SIZE!r} is the two-stage "
            "PPN, which takes only --input-size of them"
        )


def _plain(value: Any) -> Any:
    return [float(v) for v in value] if isinstance(value, list | tuple) else value


def is_two_stage(config: Mapping[str, Any]) -> bool:
    """Whether a stored method_config is the two-stage PPN's (train.ppn.two_stage_network)."""
    return config.get("design") == "two_stage"


def _input_size(config: Mapping[str, Any]) -> int:
    if is_two_stage(config):
        return read_config(config).input_size
    return split_config(config)[0].input_size


def _build(config: Mapping[str, Any], context: MethodContext) -> Any:
    if is_two_stage(config):
        return TwoStageMethod(read_config(config), context)
    arch, options = split_config(config)
    return PPNMethod(arch, context, options=options)


SPEC = MethodSpec(
    name="ppn",
    summary="train (or resume) a Pose Proposal Network",
    configs=(TWO_STAGE_SIZE, *PPN_CONFIGS),
    new_config=_new_config,
    input_size=_input_size,
    build=_build,
)
