"""Training-set pose statistics of a run (RUN/run.json "pose_statistics"): mean pose per class, reference depth.

Computed once from the training shards when a run starts (train.run.loop) and stored with it; the
mean-pose baseline of the evaluation (train.evaluation.evaluate.MeanPoseBaseline) and PPN's depth output
(train.ppn.decode: depth_ref, focal_ref) read them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from synthgen.core.geometry import nearest_rotation

__all__ = ["PoseStatistics", "pose_statistics"]


@dataclass(frozen=True)
class PoseStatistics:
    """Training-set pose statistics per class: mean translation (metres), mean rotation, count.

    depth_ref (metres) and focal_ref (pixels, of the network input) are the reference depth and
    focal length of the PPN's depth output (train.ppn.decode).
    """

    mean_t: dict[int, list[float]]
    mean_R: dict[int, list[list[float]]]
    counts: dict[int, int]
    depth_ref: float
    focal_ref: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The run.json form: obj_id keys as strings."""
        return {
            "mean_t": {str(k): v for k, v in self.mean_t.items()},
            "mean_R": {str(k): v for k, v in self.mean_R.items()},
            "counts": {str(k): v for k, v in self.counts.items()},
            "depth_ref": self.depth_ref,
            "focal_ref": self.focal_ref,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> PoseStatistics:
        """The inverse of `to_json`."""
        return cls(
            mean_t={int(k): v for k, v in data["mean_t"].items()},
            mean_R={int(k): v for k, v in data["mean_R"].items()},
            counts={int(k): int(v) for k, v in data["counts"].items()},
            depth_ref=float(data["depth_ref"]),
            focal_ref=None if data.get("focal_ref") is None else float(data["focal_ref"]),
        )


def pose_statistics(
    instances: Iterable[tuple[int, np.ndarray, np.ndarray]], focal_ref: float | None = None
) -> PoseStatistics:
    """Mean pose per class and the geometric-mean depth over (obj_id, R, t) instances.

    The mean rotation is the rotation nearest (Frobenius) the mean rotation matrix (chordal L2 mean).

    Args:
        instances: (obj_id, R (3, 3), t (3,) metres) per training instance.
        focal_ref: sqrt(f_x f_y) of the network input's K, pixels (stored as is).

    Raises:
        ValueError: no instances.
    """
    sums_t: dict[int, np.ndarray] = {}
    sums_R: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    log_z = []
    for obj_id, R, t in instances:
        obj_id = int(obj_id)
        sums_t[obj_id] = sums_t.get(obj_id, np.zeros(3)) + np.asarray(t, np.float64)
        sums_R[obj_id] = sums_R.get(obj_id, np.zeros((3, 3))) + np.asarray(R, np.float64)
        counts[obj_id] = counts.get(obj_id, 0) + 1
        log_z.append(math.log(max(float(t[2]), 1e-6)))
    if not counts:
        raise ValueError("pose_statistics: no instances in the training data")
    return PoseStatistics(
        mean_t={k: (sums_t[k] / n).tolist() for k, n in counts.items()},
        mean_R={k: nearest_rotation(sums_R[k] / n).tolist() for k, n in counts.items()},
        counts=counts,
        depth_ref=float(math.exp(np.mean(log_z))),
        focal_ref=focal_ref,
    )
