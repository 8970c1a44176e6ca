"""`python -m train e2e`: PPN and MARN in one run, started from a PPN run and a MARN run.

Small and real: the smoke dataset (8 Mitsuba-rendered images), a one-step PPN run whose detection
threshold is 0 (so that its detections, matched to the truth, feed MARN), a one-step MARN run.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import test_marn_training
import torch

from train.__main__ import main
from train.e2e import LOSS_WEIGHTS
from train.registry import get_method
from train.run.jobs import TrainJob
from train.run.loop import train_run
from train.run.run_folder import TrainSettings, checkpoint_path, load_checkpoint, load_run

dataset = test_marn_training.dataset

pytestmark = pytest.mark.slow


def _settings(**options) -> TrainSettings:
    settings = TrainSettings(batch_size=2, epochs=1, num_workers=0, augment=False, eval_points=500,
                             loss_points=100, conf_threshold=0.0)  # fmt: skip
    return dataclasses.replace(settings, method_options=options)


@pytest.fixture(scope="module")
def source_runs(dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e_sources")
    train_run(
        TrainJob(str(dataset), root / "ppn", settings=_settings()),
        progress=False,
        stop_after_steps=1,
        log=lambda s: None,
    )
    # A one-step PPN is not confident (sigmoid(-4) at every cell): raise its confidence bias so that
    # every cell passes the default threshold, as a trained PPN's object cells do
    path = checkpoint_path(root / "ppn", "last")
    ckpt = load_checkpoint(path)
    ckpt["model"]["confidence.6.bias"] += 6.0
    torch.save(ckpt, path)
    train_run(
        TrainJob(str(dataset), root / "marn", settings=_settings(flow_freeze_epochs=0), method="marn"),
        progress=False,
        stop_after_steps=1,
        log=lambda s: None,
    )
    return root / "ppn", root / "marn"


def test_a_new_e2e_run_takes_both_source_runs_configs_and_weights(dataset, source_runs):
    ppn_run, marn_run = source_runs
    spec = get_method("e2e")
    config = spec.new_config(_settings(from_ppn=str(ppn_run), from_marn=str(marn_run)), 1)
    assert config["ppn"] == json.loads((ppn_run / "run.json").read_text())["method_config"]
    assert config["marn"] == json.loads((marn_run / "run.json").read_text())["method_config"]
    assert config["loss_weights"] == list(LOSS_WEIGHTS) == [0.1, 0.05, 0.1, 0.01]
    method = load_run(ppn_run, "cpu").method  # for its context
    from train.method import MethodContext

    context = MethodContext(_settings(), method.objects, method.stats, torch.device("cpu"), str(dataset / "models"))
    e2e = spec.build(config, context)
    assert "from" in e2e.initialise_new_run()
    for part, run in (("ppn", ppn_run), ("marn", marn_run)):
        saved = load_checkpoint(checkpoint_path(run, "last"))["model"]
        mine = getattr(e2e, part).model.state_dict()
        assert saved.keys() == mine.keys() and all(torch.equal(saved[k], mine[k]) for k in saved)
    with pytest.raises(ValueError, match=r"--from-marn .*: a 'ppn' run, not a 'marn' one"):
        spec.new_config(_settings(from_marn=str(ppn_run)), 1)


def test_e2e_trains_both_parts_from_the_matched_detections_and_evaluates(dataset, source_runs, tmp_path):
    ppn_run, marn_run = source_runs
    run = tmp_path / "e2e"
    assert main(["e2e", "--data", str(dataset), "--val", str(dataset), "--out", str(run), "--epochs", "1",
                 "--batch-size", "2", "--workers", "0", "--no-augment", "--from-ppn", str(ppn_run),
                 "--from-marn", str(marn_run), "--refine-iterations", "1", "--no-progress"]) == 0  # fmt: skip
    last = load_checkpoint(checkpoint_path(run, "last"))
    steps = last["log_window"]  # the 2 steps' loss terms (fewer than a log row's 10)
    assert len(steps) == 2 and all(s["refined"] > 0 and s["ref"] > 0 and s["pose"] > 0 for s in steps)
    header = (run / "log.csv").read_text().splitlines()[0].split(",")
    assert {"pose_mm", "conf", "ref_mm", "orth", "refined"} <= set(header)
    state = last["model"]
    assert any(k.startswith("ppn.") for k in state) and any(k.startswith("marn.") for k in state)
    before = load_checkpoint(checkpoint_path(marn_run, "last"))["model"]
    changed = [k for k in before if not torch.equal(before[k], state["marn." + k])]
    assert changed  # MARN's weights moved: L_ref reached them
    report = json.loads((run / "eval" / "report.json").read_text())
    assert report["overall"]["class_mean"]["n"] > 0
    assert (run / "predictions.png").exists()
