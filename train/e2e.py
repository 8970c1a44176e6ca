"""PPN and MARN trained together: `python -m train e2e` (method 3.3: PPN's loss, and L_MARN of Eq. 3.10, in one total).

    L_total = alpha L_pose + beta L_conf + gamma L_ref + kappa L_orth
    (alpha, beta, gamma, kappa) = (0.1, 0.05, 0.1, 0.01)

Wiring of the two methods (train.ppn.method, train.marn.method), each with its own config:

    config   run.json "method_config" = {"ppn": PPN's method_config, "marn": MARN's, "loss_weights":
             [alpha, beta, gamma, kappa], "refine_iterations": K, "init": {"ppn": RUN, "marn": RUN}}.
             With --from-ppn / --from-marn the configs come from those runs and a new run starts
             from their last checkpoints (initialise_new_run); otherwise both are fresh, of --config.
    input    images as stored (input_size None); PPN reads them resized to its input on the fly
             (train.data.transforms.resize_batch_to_input), MARN cuts its crops from the stored image.
    loss     PPN's L_pose and L_conf on the resized batch (its own targets and weights inside each
             term); PPN's matched detections (its predictions in eval mode, no gradient, matched to
             the ground truth as the evaluation matches them) are MARN's initial poses: each is
             rendered (in this process) and refined once, and L_ref, L_orth are MARN's. The crop
             rotation head's loss, when the PPN has one, is added with weight alpha.
    predict  PPN's detections, each refined `refine_iterations` times by MARN.

Ours, where the method is silent: detections with no ground truth to match feed nothing (no
target); a batch without a matched detection (a fresh PPN detects nothing) trains PPN alone.
Single process only: under torchrun the two sub-networks would need one DistributedDataParallel
wrapper, not done here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.backbones.weights import WeightFileError, load_checked_state, read_torch_file
from train.data.batch import Batch
from train.data.transforms import resize_batch_to_input
from train.evaluation.matching import match_detections
from train.marn.method import SPEC as MARN_SPEC
from train.marn.refine_samples import process_renderer
from train.method import MethodContext, MethodSpec, ParameterGroup, Prediction, StepInfo
from train.ppn.method import PPN_CONFIGS
from train.ppn.method import SPEC as PPN_SPEC

__all__ = ["LOSS_WEIGHTS", "SPEC", "E2EMethod"]

LOSS_WEIGHTS = (0.1, 0.05, 0.1, 0.01)  # (alpha, beta, gamma, kappa), method 3.4.3
REFINE_ITERATIONS = 2  # MARN iterations at prediction (the method's LINEMOD setting)


class E2EMethod:
    """PPN + MARN (module docstring); satisfies train.method.Method."""

    name = "e2e"
    detects = True
    input_size = None

    def __init__(self, config: Mapping[str, Any], context: MethodContext):
        unknown = sorted(set(config) - {"ppn", "marn", "loss_weights", "refine_iterations", "init"})
        if unknown:
            raise ValueError(f"e2e method_config: unknown keys {unknown}; was the run written by a newer version?")
        weights = tuple(float(w) for w in config.get("loss_weights", LOSS_WEIGHTS))
        if len(weights) != 4 or any(w < 0 for w in weights):
            raise ValueError(f"e2e loss_weights must be 4 numbers >= 0 (alpha, beta, gamma, kappa), got {weights}")
        self.loss_weights = weights
        self.refine_iterations = int(config.get("refine_iterations", REFINE_ITERATIONS))
        self.init = dict(config.get("init") or {})
        self.ppn = PPN_SPEC.build(config["ppn"], context)
        self.marn = MARN_SPEC.build(config["marn"], context)
        self.objects = context.objects
        self.settings = context.settings
        self.device = torch.device(context.device)
        self.model = torch.nn.ModuleDict({"ppn": self.ppn.model, "marn": self.marn.model})
        self.log_fields = (*self.ppn.log_fields, "ref_mm", "orth", "refined")
        self._config = {
            "ppn": self.ppn.config, "marn": self.marn.config, "loss_weights": list(weights),
            "refine_iterations": self.refine_iterations, "init": self.init,
        }  # fmt: skip

    @property
    def label(self) -> str:
        return f"{self.ppn.label} + {self.marn.label}"

    @property
    def config(self) -> dict[str, Any]:
        return self._config

    def initialise_new_run(self) -> str | None:
        """Load the source runs' last checkpoints (the config's "init"), for a new run; a log line or None.

        Raises:
            FileNotFoundError: a source run without checkpoints/last.pt.
            train.backbones.weights.WeightFileError (a ValueError): a checkpoint that is unreadable, of an
                older trainer, or whose tensors do not fit the source run's config (keys listed).
        """
        lines = []
        for part, method in (("ppn", self.ppn), ("marn", self.marn)):
            if self.init.get(part):
                path = Path(self.init[part]) / "checkpoints" / "last.pt"  # train.run.run_folder.checkpoint_path
                # our own run's checkpoint (train.run.run_folder.load_checkpoint; the method registry is below
                # the run folder, so it reads the file itself, through the same checks)
                ckpt = read_torch_file(
                    path, kind="checkpoint", fix=f"the --from-{part} run's last checkpoint is damaged; copy it again"
                )
                if not isinstance(ckpt, Mapping) or "model" not in ckpt:
                    raise WeightFileError(f"{path}: not a checkpoint written by `python -m train` (no 'model')")
                load_checked_state(
                    method,
                    ckpt["model"],
                    path,
                    label=method.label,
                    fix=f"The --from-{part} run {self.init[part]} has another {part.upper()} architecture than "
                    "its run.json says; was its checkpoint copied from another run?",
                )
                lines.append(f"{part} from {path}")
        return "e2e starts with " + ", ".join(lines) if lines else None

    def sample_hook(self, train: bool) -> None:
        return None

    def parameter_groups(self) -> list[ParameterGroup]:
        groups = [dataclasses.replace(g, name=f"ppn.{g.name}") for g in self.ppn.parameter_groups()]
        return groups + [ParameterGroup("marn", tuple(self.marn.model.parameters()))]

    def targets(self, batch: Batch) -> None:
        return None  # PPN's come from the resized batch inside loss_terms

    def _small(self, images: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return resize_batch_to_input(images, K, self.ppn.input_size)

    def loss_terms(self, batch: Batch, targets: None, step: StepInfo) -> dict[str, torch.Tensor]:
        """alpha L_pose + beta L_conf (+ alpha L_crop) + gamma L_ref + kappa L_orth (module docstring).

        Raises:
            ValueError: under torchrun with more than one rank (the two parts' steps bypass the
                DistributedDataParallel wrapper, so the ranks' gradients would not be reduced).
        """
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            if torch.distributed.get_world_size() > 1:
                raise ValueError("e2e trains in one process only; run it without torchrun (or with one rank)")
        alpha, beta, gamma, kappa = self.loss_weights
        small, K_small = self._small(batch.image, batch.K)
        b_small = dataclasses.replace(batch, image=small, K=K_small)
        terms = self.ppn.loss_terms(b_small, self.ppn.targets(b_small), step)
        total = alpha * terms["pose"] + beta * terms["conf"]
        if "crop_rot" in terms:
            total = total + alpha * terms["crop_rot"]
        self.marn.model.set_flow_trainable(step.epoch >= self.marn.options.flow_freeze_epochs)
        rows = self._matched(batch, small, K_small)
        zero = total.new_zeros(())
        ref = orth = zero
        if rows is not None:
            index, cls, R0, t0, R_gt, t_gt = rows
            K = batch.K[index].float()
            render_many = process_renderer(None, self.marn.options.spp).render_many
            crops = self.marn.crops(batch.image, index, K, cls, R0, t0, render_many)
            ref, orth = self.marn.update_loss(crops, K, cls, R0, t0, R_gt, t_gt)
            total = total + gamma * ref + kappa * orth
        n = zero + (0 if rows is None else len(rows[0]))
        return {**terms, "total": total, "ref": ref, "orth": orth, "refined": n}

    def _matched(self, batch: Batch, small: torch.Tensor, K_small: torch.Tensor) -> Any:
        """(image index, class, detected R, t, true R, t) of PPN's detections matched to the truth, or None."""
        training = self.ppn.model.training
        self.ppn.model.eval()
        try:
            detections = self.ppn.predict(small, K_small).detections
        finally:
            self.ppn.model.train(training)
        picked = []
        for b, ids, gt in batch.instances():
            if not ids:
                continue
            classes = [self.objects.index_of(i) for i in ids]
            match = match_detections(classes, [t for _, t in gt], detections[b], K_small[b].double().numpy())
            for i, m in enumerate(match):
                if m is not None:
                    d = detections[b][m]
                    picked.append((b, classes[i], d.R, d.t, torch.from_numpy(gt[i][0]), torch.from_numpy(gt[i][1])))
        if not picked:
            return None
        index = torch.tensor([p[0] for p in picked])
        cls = torch.tensor([p[1] for p in picked], device=self.device)
        R0, t0, R_gt, t_gt = (torch.stack([p[j] for p in picked]).float().to(self.device) for j in (2, 3, 4, 5))
        return index, cls, R0, t0, R_gt, t_gt

    def log_values(self, terms: Mapping[str, float]) -> dict[str, float]:
        return {
            **self.ppn.log_values(terms),
            "ref_mm": terms["ref"],
            "orth": terms["orth"],
            "refined": terms["refined"],
        }

    @torch.no_grad()
    def predict(self, images: torch.Tensor, K: torch.Tensor) -> Prediction:
        """PPN's detections on the resized images, each refined `refine_iterations` times on the stored ones.

        Args:
            images: (B, 3, H, W) as stored. K: (B, 3, 3) of the stored images.
        """
        small, K_small = self._small(images, K)
        prediction = self.ppn.predict(small, K_small)
        render_many = process_renderer(None, self.marn.options.spp).render_many
        refined = self.marn.refine_detections(images, K, prediction.detections, self.refine_iterations, render_many)
        return Prediction(refined[-1], raw=(prediction, K_small))

    def predicted_classes(
        self, prediction: Prediction, index: int, K: torch.Tensor, translations: Sequence[np.ndarray]
    ) -> list[int] | None:
        ppn_prediction, K_small = prediction.raw
        return self.ppn.predicted_classes(ppn_prediction, index, K_small[index], translations)

    def state_dict(self) -> dict[str, Any]:
        return self.model.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state)

    def load_weights(self, path: str | Path) -> str:
        return self.ppn.load_weights(path)


def _source_meta(run: str, part: str) -> dict[str, Any]:
    """A source run's run.json (the current layout, "method" and "method_config"); ValueError naming it."""
    import json

    path = Path(run) / "run.json"
    try:
        meta = json.loads(path.read_text())
        meta["method"], meta["method_config"], meta["obj_ids"]
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"--from-{part} {run}: no run.json of a trained run there ({exc})") from exc
    return meta


def _new_config(settings: Any, num_classes: int) -> dict[str, Any]:
    """Both parts' configs: from --from-ppn / --from-marn runs, else fresh ones of settings.config."""
    options = dict(settings.method_options)
    init = {"ppn": options.pop("from_ppn", None), "marn": options.pop("from_marn", None)}
    refine = options.pop("refine_iterations", None)
    if options:
        raise ValueError(f"e2e options: unknown {sorted(options)}")
    parts = {}
    for part, spec, expected in (("ppn", PPN_SPEC, "ppn"), ("marn", MARN_SPEC, "marn")):
        if init[part]:
            meta = _source_meta(init[part], part)
            if meta["method"] != expected:
                raise ValueError(f"--from-{part} {init[part]}: a {meta['method']!r} run, not a {expected!r} one")
            if len(meta["obj_ids"]) != num_classes:
                raise ValueError(
                    f"--from-{part} {init[part]}: {len(meta['obj_ids'])} classes, the data has {num_classes}"
                )
            parts[part] = meta["method_config"]
        else:
            parts[part] = spec.new_config(dataclasses.replace(settings, method_options={}), num_classes)
    return {
        **parts, "loss_weights": list(LOSS_WEIGHTS),
        "refine_iterations": REFINE_ITERATIONS if refine is None else int(refine), "init": init,
    }  # fmt: skip


SPEC = MethodSpec(
    name="e2e",
    summary="train PPN and MARN end to end (L_total = 0.1 L_pose + 0.05 L_conf + 0.1 L_ref + 0.01 L_orth)",
    configs=tuple(PPN_CONFIGS),
    new_config=_new_config,
    # The PPN's input: the loop measures the training set's focal length there (PPN's pose statistics);
    # the method itself reads images as stored (E2EMethod.input_size None).
    input_size=lambda config: PPN_SPEC.input_size(config["ppn"]),
    build=lambda config, context: E2EMethod(config, context),
)
