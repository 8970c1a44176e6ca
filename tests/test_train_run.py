"""Real training of the tiny PPN on a small rendered dataset: loss falls, checkpoints, exact resume, eval, CLI.

Also: a run whose train and val data are only shard URLs (models folder recorded in run.json), and
a run.json of the older layout ("ppn_config") that still loads.
"""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from ppn_oracle import oracle_ppn

from synthgen.dataset.manifest import dataset_shards
from synthgen.dataset.pipeline import run_render
from synthgen.scene.config import load_scene_config
from train.__main__ import main
from train.run.jobs import TrainJob
from train.run.loop import budget_plan, train_run
from train.run.run_folder import RunError, TrainSettings
from train.run.workflow import train_and_evaluate

pytestmark = pytest.mark.slow

SMOKE = Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml"
FAST = TrainSettings(batch_size=4, num_workers=0, val_every=0, checkpoint_every=1000, log_every=3,
                     max_val_images=None, eval_points=2000, loss_points=300, augment=False)  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """16 rendered smoke images (Mitsuba): 12 train, 4 val."""
    cfg = load_scene_config(SMOKE)
    cfg = replace(
        cfg,
        output=replace(cfg.output, images=16, shard_size=4, splits=(("train", 0.75), ("val", 0.25))),
        render=replace(cfg.render, renderer="mitsuba"),
    )
    out = tmp_path_factory.mktemp("smoke_dataset")
    run_render(cfg, out, workers=1, progress=False)
    return out


def log_rows(run: Path, kind: str = "train") -> list[dict[str, str]]:
    with (run / "log.csv").open(newline="") as f:
        return [r for r in csv.DictReader(f) if r["kind"] == kind]


def test_tiny_ppn_loss_falls_and_the_run_is_evaluated(dataset, tmp_path):
    run = tmp_path / "run"
    result = train_and_evaluate(
        TrainJob(str(dataset), run, val=str(dataset), settings=replace(FAST, epochs=12)),
        progress=False,
        log=lambda s: None,
    )
    rows = log_rows(run)
    first, last = float(rows[0]["loss"]), float(rows[-1]["loss"])
    first_pose, last_pose = float(rows[0]["pose_mm"]), float(rows[-1]["pose_mm"])
    assert int(rows[-1]["step"]) == 36
    assert last < 0.6 * first, (first, last)
    assert last_pose < 0.6 * first_pose, (first_pose, last_pose)
    assert (run / "checkpoints" / "last.pt").exists()
    assert (run / "learning_curve.png").stat().st_size > 1000
    for name in ("report.json", "report.csv", "baseline.json", "baseline.csv"):
        assert (run / "eval" / name).exists()
    report = json.loads((run / "eval" / "report.json").read_text())
    assert report["per_class"][0]["class_name"] == "die"
    assert report["per_class"][0]["n"] == result["report"]["overall"]["pooled"]["n"] > 0


def test_a_stopped_run_resumes_to_exactly_the_weights_of_an_uninterrupted_one(dataset, tmp_path):
    settings = replace(FAST, epochs=3, shuffle_buffer=4, augment=True)  # 9 steps, augmentation and shuffling on
    train_run(TrainJob(str(dataset), tmp_path / "straight", settings=settings), progress=False, log=lambda s: None)
    stopped = train_run(
        TrainJob(str(dataset), tmp_path / "resumed", settings=settings),
        progress=False,
        stop_after_steps=4,
        log=lambda s: None,
    )
    assert stopped == {"step": 4, "stopped": True}
    messages: list[str] = []
    train_run(TrainJob(str(dataset), tmp_path / "resumed", settings=settings), progress=False, log=messages.append)
    assert any("resuming" in m and "step 4" in m for m in messages)
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "last.pt", weights_only=True)
    assert a["state"]["step"] == b["state"]["step"] == 9
    for name, value in a["model"].items():
        assert torch.equal(value, b["model"][name]), name
    assert [r["loss"] for r in log_rows(tmp_path / "straight")] == [r["loss"] for r in log_rows(tmp_path / "resumed")]


def test_resuming_with_other_settings_is_an_error_naming_the_setting(dataset, tmp_path):
    train_run(
        TrainJob(str(dataset), tmp_path / "run", settings=replace(FAST, epochs=1)), progress=False, log=lambda s: None
    )
    with pytest.raises(RunError, match=r"lr: 0.001 -> 0.01.*new --out"):
        train_run(TrainJob(str(dataset), tmp_path / "run", settings=replace(FAST, epochs=1, lr=0.01)), progress=False)


def test_resuming_from_a_last_checkpoint_of_another_architecture_names_it_and_lists_the_shapes(dataset, tmp_path):
    from train.ppn.network import PPN, ppn_config
    from train.run.run_folder import checkpoint_path, save_checkpoint

    run = tmp_path / "run"
    train_run(TrainJob(str(dataset), run, settings=replace(FAST, epochs=1)), progress=False, log=lambda s: None)
    last = checkpoint_path(run, "last")
    ckpt = torch.load(last, weights_only=True)
    save_checkpoint(last, {**ckpt, "model": PPN(ppn_config("tiny", 5)).state_dict()})  # 5 classes, not 1
    with pytest.raises(ValueError, match=rf"{re.escape(str(last))}: the weights do not match PPN tiny.*shapes \("):
        train_run(TrainJob(str(dataset), run, settings=replace(FAST, epochs=2)), progress=False, log=lambda s: None)


def test_cli_trains_and_evaluates_writing_the_json_report(dataset, tmp_path, capsys):
    run = tmp_path / "cli_run"
    args = ["ppn", "--data", str(dataset), "--val", str(dataset), "--out", str(run), "--epochs", "1",
            "--batch-size", "4", "--workers", "0", "--no-progress", "--device", "cpu"]  # fmt: skip
    assert main(args) == 0
    out_json = tmp_path / "eval.json"
    assert main(["eval", "--run", str(run), "--data", str(dataset), "--json", str(out_json), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "Per class" in printed and "mean-pose baseline" in printed
    assert json.loads(out_json.read_text())["overall"]["pooled"]["n"] > 0
    sheet = tmp_path / "predictions.png"
    assert main(["show", "--run", str(run), "--data", str(dataset), "--out", str(sheet), "--n", "3"]) == 0
    from PIL import Image

    assert Image.open(sheet).size[0] == 3 * 320


def test_run_json_records_the_threads_and_this_sessions_step_time_and_data_wait(dataset, tmp_path):
    run = tmp_path / "run"
    before = torch.get_num_threads()
    try:
        args = ["ppn", "--data", str(dataset), "--out", str(run), "--epochs", "2", "--batch-size", "4",
                "--workers", "1", "--no-progress", "--threads", "1", "--val-every", "0"]  # fmt: skip
        assert main(args) == 0
    finally:
        torch.set_num_threads(before)
    meta = json.loads((run / "run.json").read_text())
    assert meta["threads"] == 1
    timing = meta["step_timing"]
    assert timing["steps"] == 2 * 3 - 1  # 12 images in batches of 4, two epochs; the first step left out
    assert 0 < timing["seconds_per_step_median"] and 0 < timing["seconds_per_step_mean"]
    assert 0 <= timing["data_wait_share"] <= 1


def test_cli_names_a_missing_run_folder(tmp_path, capsys):
    assert main(["eval", "--run", str(tmp_path / "nope"), "--data", str(tmp_path)]) == 2
    assert "run.json: missing" in capsys.readouterr().err


# `python -m train` with SIGINT back to Python's default handler first: a child inherits the
# disposition of its parent, and one started from a backgrounded shell has SIGINT ignored.
TRAIN_CLI_WITH_SIGINT = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from train.__main__ import main; sys.exit(main(sys.argv[1:]))"
)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signalled_training_run_saves_a_checkpoint_and_the_same_command_resumes(dataset, tmp_path, sig):
    run = tmp_path / "run"
    cmd = [sys.executable, "-c", TRAIN_CLI_WITH_SIGINT, "ppn", "--data", str(dataset), "--out", str(run),
           "--epochs", "50", "--batch-size", "4", "--workers", "0", "--no-progress",
           "--checkpoint-every", "100000"]  # fmt: skip
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while time.time() < deadline and not ((run / "log.csv").exists() and log_rows(run)):
        time.sleep(0.2)
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out.decode()
    step = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["state"]["step"]
    assert step >= 10  # the first log row is written at step 10
    assert b"checkpoint saved" in out
    messages: list[str] = []
    from train.__main__ import default_size, size_schedule

    size = default_size("ppn", "cpu")  # what the command chose, as on this CPU-only test machine
    settings = replace(TrainSettings(), config=size, epochs=50, batch_size=4, num_workers=0, checkpoint_every=100000,
                       **size_schedule(size))  # fmt: skip
    again = train_run(
        TrainJob(str(dataset), run, settings=settings), progress=False, stop_after_steps=step + 1, log=messages.append
    )
    assert again == {"step": step + 1, "stopped": True}
    assert any(f"resuming {run} at step {step}" in m for m in messages)


def test_a_perfect_predictor_scores_100_on_every_metric_through_the_whole_evaluation_path(dataset):
    """Raw outputs that decode to the ground truth go through resize, decode, NMS, matching and the report."""
    import math

    from torch.utils.data import DataLoader

    from train.data.batch import collate_samples
    from train.data.streams import ShardStream, StreamOptions
    from train.data.transforms import resize_to_input
    from train.evaluation.evaluate import evaluate_model
    from train.evaluation.metrics import build_report
    from train.ppn.network import ppn_config

    cfg = ppn_config("tiny", 1)
    options = StreamOptions(transform=lambda d, rng: resize_to_input(d, cfg.input_size))
    stream = ShardStream(str(dataset), split="val", shuffle_shards=False, options=options)
    batches = list(DataLoader(stream, batch_size=2, collate_fn=collate_samples))
    method, objects, stats = oracle_ppn(batches, dataset / "models", n_points=2000)
    records, _ = evaluate_model(method, batches, objects, stats, progress=False, baseline=False)
    row = build_report(records)["overall"]["pooled"]
    assert row["n"] == sum(int(b.valid.sum()) for b in batches) > 0
    for key in ("add_s_10pct", "add_s_2cm", "proj2d_5px", "detected_pct", "detected_any_class_pct"):
        assert row[key] == 100.0, (key, row)
    assert row["add_s_auc"] > 99.5
    assert max(r["add_m"] for r in records) < 1e-4
    assert not math.isnan(max(r["proj2d_px"] for r in records))


def shard_urls(dataset: Path, split: str, scheme: str) -> str:
    """The split's shards as "::"-joined WebDataset URLs: "pipe:cat PATH" or "file://PATH"."""
    paths = [Path(entry.path).resolve() for entry in dataset_shards(dataset, split)]
    assert paths, split
    return "::".join(f"pipe:cat {p}" if scheme == "pipe" else f"file://{p}" for p in paths)


def test_a_run_on_shard_urls_only_reaches_its_final_evaluation_and_eval_finds_the_models(dataset, tmp_path, capsys):
    train_urls, val_urls = shard_urls(dataset, "train", "pipe"), shard_urls(dataset, "val", "file")
    models = dataset / "models"
    run = tmp_path / "url_run"
    args = ["ppn", "--data", train_urls, "--val", val_urls, "--out", str(run), "--epochs", "1", "--batch-size", "4",
            "--workers", "0", "--no-progress", "--device", "cpu"]  # fmt: skip
    assert main(args) == 2  # URLs only: no models folder to find
    assert "--models" in capsys.readouterr().err
    assert main([*args, "--models", str(models)]) == 0
    meta = json.loads((run / "run.json").read_text())
    assert meta["method"] == "ppn" and meta["method_config"]["name"] == "cpu"  # the two-stage size, the CPU default
    assert meta["models"] == str(models.resolve())
    for name in ("report.json", "report.csv", "baseline.json", "baseline.csv", "records.csv"):
        assert (run / "eval" / name).exists(), name
    assert (run / "predictions.png").exists()
    capsys.readouterr()
    out_json = tmp_path / "eval.json"
    assert main(["eval", "--run", str(run), "--data", val_urls, "--json", str(out_json), "--no-progress"]) == 0
    assert "Per class" in capsys.readouterr().out
    assert json.loads(out_json.read_text())["overall"]["pooled"]["n"] > 0
    sheet = tmp_path / "sheet.png"
    assert main(["show", "--run", str(run), "--data", val_urls, "--out", str(sheet), "--n", "2",
                 "--models", str(models)]) == 0  # fmt: skip
    assert sheet.stat().st_size > 1000
    assert main(["eval", "--run", str(run), "--data", val_urls, "--models", str(tmp_path)]) == 2
    assert f"--models {tmp_path}: no models_info.json" in capsys.readouterr().err


def test_a_run_json_of_the_older_layout_still_loads_evaluates_and_resumes(dataset, tmp_path, capsys):
    run = tmp_path / "old_run"
    train_run(TrainJob(str(dataset), run, settings=replace(FAST, epochs=1)), progress=False, log=lambda s: None)
    meta = json.loads((run / "run.json").read_text())
    meta["ppn_config"] = meta.pop("method_config")
    del meta["method"], meta["models"]
    (run / "run.json").write_text(json.dumps(meta))
    assert main(["eval", "--run", str(run), "--data", str(dataset), "--no-progress", "--max-images", "2"]) == 0
    # Shard URLs and no --models: the run's training data folder is the models folder, as before.
    val_urls = shard_urls(dataset, "val", "file")
    assert main(["eval", "--run", str(run), "--data", val_urls, "--no-progress", "--max-images", "2"]) == 0
    assert "PPN tiny on" in capsys.readouterr().out
    messages: list[str] = []
    result = train_run(
        TrainJob(str(dataset), run, settings=replace(FAST, epochs=2)), progress=False, log=messages.append
    )
    assert result == {"step": 6, "stopped": False}
    assert any("resuming" in m and "step 3" in m for m in messages)
    rewritten = json.loads((run / "run.json").read_text())
    assert rewritten["method"] == "ppn" and rewritten["method_config"] == meta["ppn_config"]
    assert "ppn_config" not in rewritten and rewritten["models"] == str((dataset / "models").resolve())


def test_budget_plan_fits_the_rest_of_the_budget_keeping_a_reserve():
    # first plan: 15% kept for validations; 600 s budget, 30 s gone, 1.5 s a step -> (510 - 30) / 1.5 = 320 more
    assert budget_plan(25, 1.5, 30.0, 600.0, first=True) == 25 + 320
    # second plan: 3% kept; (582 - 120) / 1.4 = 330 more
    assert budget_plan(100, 1.4, 120.0, 600.0, first=False) == 100 + 330
    assert budget_plan(100, 2.0, 700.0, 600.0, first=False) == 101  # over budget: one more step


def test_a_budgeted_run_plans_its_steps_twice_and_records_the_second_plan(dataset, tmp_path, monkeypatch):
    """The loop's wiring of the two plans, whatever the machine's speed (budget_plan's own arithmetic is the
    test above). The second plan comes 20 steps after the first, so the first is held to at least 50 steps,
    and the second to 3 more than its step, so that the run ends there; the 2-minute budget only bounds it."""
    import train.run.loop

    def plan(step, per_step_s, elapsed_s, budget_s, first):
        planned = budget_plan(step, per_step_s, elapsed_s, budget_s, first)
        return max(planned, 50) if first else min(planned, step + 3)

    monkeypatch.setattr(train.run.loop, "budget_plan", plan)
    run = tmp_path / "run"
    messages: list[str] = []
    settings = replace(FAST, epochs=10_000, max_minutes=2.0)
    train_run(TrainJob(str(dataset), run, settings=settings), progress=False, log=messages.append)
    plans = [m for m in messages if "s/step ->" in m]
    assert len(plans) == 2, messages
    planned = int(plans[-1].rsplit("->", 1)[1].split()[0])
    meta = json.loads((run / "run.json").read_text())
    assert meta["planned_fixed_by_time"] == planned
    last = int(log_rows(run)[-1]["step"]) if log_rows(run) else 0
    assert last <= planned
