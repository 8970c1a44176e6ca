"""A PPN whose raw outputs decode exactly to the ground truth: the evaluation path's perfect predictor.

Used by tests that drive resize, decode, NMS, matching and the reports with known answers.
"""

from __future__ import annotations

import torch

from synthgen.core.geometry import rotation_matrix_to_quaternion


def oracle_ppn(batches: list, dataset_models, n_points: int):
    """A PPNMethod (tiny, one class) that returns, batch after batch, outputs decoding to each batch's poses.

    Args:
        batches: collated batches at the tiny PPN's input size, in the order they will be predicted.
        dataset_models: the dataset's BOP models folder.
        n_points: model points per class for the metrics.

    Returns:
        (method, objects, stats): the method, its ObjectSet and the PoseStatistics the outputs assume.
    """
    from train.data.objects import load_object_set
    from train.data.pose_stats import PoseStatistics
    from train.method import MethodContext
    from train.ppn.method import PPNMethod
    from train.ppn.network import ppn_config
    from train.ppn.targets import build_ppn_targets
    from train.run.run_folder import TrainSettings

    cfg = ppn_config("tiny", 1)
    K0 = batches[0].K[0]
    stats = PoseStatistics({}, {}, {}, depth_ref=0.15, focal_ref=float((K0[0, 0] * K0[1, 1]).sqrt()) * 1.3)

    def oracle_outputs(batch):
        targets = build_ppn_targets(batch, torch.tensor([-1, 0]), 1, cfg.input_size, cfg.grid)
        assert targets.dropped == 0  # every instance has its own cell, so a perfect prediction exists
        B, S = targets.conf.shape[0], cfg.grid
        quat = torch.zeros(B, 1, 4, S, S)
        quat[:, :, 0] = 1
        for b, k, y, x in targets.object_cells.nonzero().tolist():
            quat[b, k, :, y, x] = torch.as_tensor(rotation_matrix_to_quaternion(targets.R[b, k, y, x].double().numpy()))
        off = targets.offset.clamp(1e-5, 1 - 1e-5)
        f = (batch.K[:, 0, 0] * batch.K[:, 1, 1]).sqrt().view(B, 1, 1, 1)
        depth = torch.log(targets.t[..., 2].clamp_min(1e-6) / stats.depth_ref * stats.focal_ref / f)
        conf = torch.where(targets.object_cells, 8.0, -8.0)
        return {"quat": quat, "offset": torch.log(off / (1 - off)).permute(0, 1, 4, 2, 3), "depth": depth, "conf": conf}

    class Oracle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.queue = [oracle_outputs(b) for b in batches]

        def forward(self, images):
            return self.queue.pop(0)

    objects = load_object_set(dataset_models, [1], n_points=n_points)
    method = PPNMethod(cfg, MethodContext(TrainSettings(), objects, stats, torch.device("cpu")), model=Oracle())
    return method, objects, stats
