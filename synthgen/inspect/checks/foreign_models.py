"""The models a foreign dataset (no scene config) is checked against: DIR/models, BOP's meshes
in mm, and DIR/models_eval when there is one.

See synthgen.inspect.qa's module docstring ("Without a scene config").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.inspect.checks.report import CheckReport

__all__ = ["ForeignModels", "check_models_eval"]


class ForeignModels:
    """The dataset's own BOP models (DIR/models/obj_XXXXXX.ply, mm), read once per obj_id, in metres.

    Attributes:
        folder: DIR/models.
        image_size: (width, height) of BOP's DIR/camera.json, if it has one, else None.
    """

    def __init__(self, root: Path, report: CheckReport):
        self.folder, self.report = root / "models", report
        self._meshes: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
        self.image_size: tuple[Any, Any] | None = None
        try:
            camera = json.loads((root / "camera.json").read_text())
            self.image_size = (camera.get("width"), camera.get("height"))
        except (OSError, ValueError, AttributeError):
            pass

    def get(self, obj_id: int, rel: str, key: str, instance: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices (n, 3) metres, faces (m, 3)) of a class, or None (a `decode` failure, once per class)."""
        if obj_id not in self._meshes:
            from synthgen.assets.mesh import read_ply
            from synthgen.dataset.bop_io import MM_PER_M

            path = self.folder / f"obj_{obj_id:06d}.ply"
            try:
                mesh = read_ply(path)
                self._meshes[obj_id] = (np.asarray(mesh.vertices, float) / MM_PER_M, np.asarray(mesh.faces))
            except (OSError, ValueError) as exc:
                self._meshes[obj_id] = None
                self.report.add(
                    "decode",
                    f"obj_id {obj_id}: no readable model {path} ({exc}); its instances' masks, gt_info and "
                    "in_view were not checked (put the dataset's BOP models folder, in mm, at DIR/models)",
                    rel,
                    key,
                    instance,
                )
        return self._meshes[obj_id]


def check_models_eval(root: Path, report: CheckReport) -> None:
    """DIR/models_eval (BOP's evaluation meshes, as import-bop copies them), when there is one, holds a
    PLY for every object of DIR/models/models_info.json and lists the same objects. Masks and gt_info
    are checked against DIR/models, the meshes BOP rendered them from."""
    folder = root / "models_eval"
    if not folder.is_dir():
        return
    try:
        ids = sorted(int(k) for k in json.loads((root / "models" / "models_info.json").read_text()))
        eval_ids = sorted(int(k) for k in json.loads((folder / "models_info.json").read_text()))
    except (OSError, ValueError, TypeError) as exc:
        report.add("decode", f"{folder}: models_info.json of models/ or models_eval/ unreadable ({exc})")
        return
    missing = [i for i in eval_ids if not (folder / f"obj_{i:06d}.ply").is_file()]
    if eval_ids != ids or missing:
        report.add(
            "decode",
            f"{folder}: lists objects {eval_ids} (PLY missing for {missing}), models/ lists {ids} (expected the "
            "same objects, each with its obj_XXXXXX.ply; remove a stale models_eval/)",
        )
