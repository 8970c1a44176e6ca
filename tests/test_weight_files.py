"""Checkpoints and weight files read with torch.load(weights_only=True): the round trip with the RNG
states, files of another architecture, damaged files and older pickled checkpoints, and the CLI's
exit 2 on a damaged checkpoint. Tiny modules and hand-made run folders only; nothing is trained."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_run_folder import write_models
from torch import nn

from train.__main__ import main
from train.backbones.weights import WeightFileError, load_state_dict_file
from train.data.pose_stats import PoseStatistics
from train.ppn.network import PPN, ppn_config
from train.run.run_folder import (
    TrainSettings,
    checkpoint_path,
    load_checkpoint,
    load_run,
    restore_rng_state,
    save_checkpoint,
)

REPO = Path(__file__).resolve().parents[1]


def draws() -> tuple[list[float], list[float], list[float], float]:
    """One draw from each global RNG: torch, numpy's uniform and Gaussian (its cached pair), Python's."""
    return torch.rand(3).tolist(), np.random.rand(3).tolist(), np.random.randn(1).tolist(), random.random()


def tiny_model() -> nn.Module:
    return nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.Flatten(), nn.Linear(16, 2))


def ppn_run(folder: Path, num_classes: int = 1) -> Path:
    """A hand-made PPN run folder (run.json, models/) of the tiny config for one class; no checkpoint."""
    write_models(folder / "models", obj_ids=(2,))
    stats = PoseStatistics({2: [0.0, 0.0, 0.5]}, {2: np.eye(3).tolist()}, {2: 1}, depth_ref=0.5, focal_ref=400.0)
    meta = {
        "settings": asdict(TrainSettings(eval_points=100)),
        "method": "ppn",
        "method_config": asdict(ppn_config("tiny", num_classes)),
        "obj_ids": [2],
        "pose_statistics": stats.to_json(),
        "max_objects": 8,
        "data": None,
        "models": str(folder / "models"),
    }
    (folder / "run.json").write_text(json.dumps(meta))
    return folder


def damaged(tmp_path: Path, how: str) -> Path:
    """A file that torch.load cannot read: a checkpoint cut in half (zip or legacy format), empty, random bytes."""
    path = tmp_path / f"{how}.pt"
    if how == "empty":
        path.write_bytes(b"")
    elif how == "random_bytes":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    else:
        whole = tmp_path / "whole.pt"
        torch.save({"model": tiny_model().state_dict()}, whole, _use_new_zipfile_serialization=how == "half_zip")
        data = whole.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


def test_a_checkpoint_reads_back_with_weights_only_and_restores_the_rng_states_exactly(tmp_path):
    model = tiny_model()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.randn(2, 3, 4, 4)).sum().backward()
    optimiser.step()
    torch.manual_seed(3), np.random.seed(4), random.seed(5)
    np.random.randn(1)  # numpy's legacy Gaussian now holds a cached value (has_gauss = 1)
    path = checkpoint_path(tmp_path, "last")
    save_checkpoint(path, {"model": model.state_dict(), "optimiser": optimiser.state_dict(),
                           "state": {"step": 7, "elapsed_s": 1.5}, "log_window": [{"loss": 0.25}]})  # fmt: skip
    expected = draws()

    torch.load(path, weights_only=True)  # the file itself holds nothing weights_only refuses
    torch.manual_seed(99), np.random.seed(99), random.seed(99)
    ckpt = load_checkpoint(path)
    restore_rng_state(ckpt["rng"])
    assert draws() == expected
    assert ckpt["state"] == {"step": 7, "elapsed_s": 1.5} and ckpt["log_window"] == [{"loss": 0.25}]
    resumed = torch.optim.Adam(tiny_model().parameters(), lr=1e-3)
    resumed.load_state_dict(ckpt["optimiser"])
    assert resumed.state_dict()["state"][0]["exp_avg"].equal(optimiser.state_dict()["state"][0]["exp_avg"])


def test_an_older_checkpoint_with_pickled_objects_names_the_file_and_what_to_do(tmp_path):
    path = tmp_path / "last.pt"
    torch.save({"model": tiny_model().state_dict(), "rng": np.random.get_state(), "run": Path("x")}, path)
    with pytest.raises(WeightFileError, match=r"holds pickled Python objects .*numpy\.ndarray") as err:
        load_checkpoint(path)
    message = str(err.value)
    assert message.startswith(str(path)) and "pathlib" in message and "--out" in message and "'model'" in message


def test_a_weight_file_of_another_architecture_lists_the_mismatched_keys_and_shapes(tmp_path):
    state = tiny_model().state_dict()
    state["3.weight"] = torch.zeros(5, 16)  # the model's is (2, 16)
    del state["0.bias"]
    for i in range(7):
        state[f"head.{i}.weight"] = torch.zeros(1)
    path = tmp_path / "other.pt"
    torch.save({"state_dict": state}, path)
    model = tiny_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(WeightFileError, match="the weights do not match tiny net") as err:
        load_state_dict_file(model, path, label="tiny net", fix="Give the tiny net's own file.")
    message = str(err.value)
    assert message.startswith(str(path)) and message.endswith("Give the tiny net's own file.")
    assert "missing keys (1): 0.bias" in message
    listed = ", ".join(f"head.{i}.weight" for i in range(5))
    assert f"unexpected keys (7): {listed} and 2 more" in message
    assert "shapes (1): 3.weight (5, 16) vs model (2, 16)" in message
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())  # nothing loaded


def test_a_run_checkpoint_of_another_config_is_an_error_naming_the_checkpoint_and_the_shapes(tmp_path):
    run = ppn_run(tmp_path / "run")
    save_checkpoint(checkpoint_path(run, "last"), {"model": PPN(ppn_config("tiny", 3)).state_dict()})
    with pytest.raises(WeightFileError, match=r"last\.pt: the weights do not match PPN tiny") as err:
        load_run(run, checkpoint="last")
    assert "shapes (" in str(err.value) and "vs model (" in str(err.value) and "another run folder" in str(err.value)


@pytest.mark.parametrize("how", ["half_zip", "half_legacy", "empty", "random_bytes"])
def test_a_damaged_file_is_an_error_naming_it_truncated_or_not_a_pytorch_file(tmp_path, how):
    path = damaged(tmp_path, how)
    for load in (load_checkpoint, lambda p: load_state_dict_file(tiny_model(), p, label="tiny", fix="-")):
        with pytest.raises(WeightFileError, match="truncated or not a PyTorch file") as err:
            load(path)
        assert str(err.value).startswith(f"{path}: ")
        assert err.value.__cause__ is None and err.value.__suppress_context__  # no zipfile/pickle traceback below


def test_cli_eval_of_a_truncated_checkpoint_exits_2_naming_the_file_without_a_traceback(tmp_path):
    run = ppn_run(tmp_path / "run")
    path = checkpoint_path(run, "best")
    path.parent.mkdir(parents=True)
    path.write_bytes(damaged(tmp_path, "half_zip").read_bytes())
    proc = subprocess.run(
        [sys.executable, "-m", "train", "eval", "--run", str(run), "--data", str(tmp_path), "--models",
         str(run / "models"), "--device", "cpu", "--no-progress"],
        cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert f"error: {path}: truncated or not a PyTorch file" in proc.stderr and "Traceback" not in proc.stderr


def test_cli_eval_of_a_checkpoint_of_another_config_exits_2_listing_the_shapes(tmp_path, capsys):
    run = ppn_run(tmp_path / "run")
    path = checkpoint_path(run, "best")
    save_checkpoint(path, {"model": PPN(ppn_config("tiny", 3)).state_dict()})
    args = ["eval", "--run", str(run), "--data", str(tmp_path), "--models", str(run / "models"), "--device", "cpu"]
    assert main(args) == 2
    assert f"error: {path}: the weights do not match PPN tiny" in capsys.readouterr().err
