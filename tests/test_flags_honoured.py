"""Every option of `python -m train` either does what its help says or is refused (exit 2, naming it).

The three ways `eval` runs (a PPN run alone; a MARN run refining perturbed ground truth, --refine K;
a PPN run's detections refined by a MARN run, --marn with --refine K) each write --json (with the CSV
beside it) and --bop-results. The runs are as cheap as the trainer's other CLI tests make them: the
8-image smoke dataset, a PPN of one training step, a MARN of two steps on 64-pixel crops. A PPN of one
step detects nothing, so where the rows of --bop-results are checked the PPN run's network is, as eval
loads it, the perfect predictor of tests/ppn_oracle.py (every detection is a ground-truth pose).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from smoke_dataset import render_smoke_dataset
from test_bop_results import load_bop_results

from synthgen.dataset.manifest import dataset_shards
from synthgen.dataset.shards import iter_shard
from train.__main__ import _flag_conflicts, _parser, main
from train.run.jobs import TrainJob

BOP_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
VAL_SHARD = 1  # render_smoke_dataset: train = global shard 0, val = global shard 1 (the BOP scene_id)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return render_smoke_dataset(tmp_path_factory.mktemp("flags_dataset"))


@pytest.fixture(scope="module")
def ppn_run(dataset, tmp_path_factory) -> Path:
    """A PPN run of one training step (its scores do not matter here, only what eval writes)."""
    from train.run.loop import train_run
    from train.run.run_folder import TrainSettings

    run = tmp_path_factory.mktemp("flags_ppn") / "run"
    settings = TrainSettings(batch_size=4, num_workers=0, val_every=0, epochs=1, eval_points=200, loss_points=100,
                             augment=False)  # fmt: skip
    train_run(TrainJob(str(dataset), run, settings=settings), progress=False, log=lambda s: None)
    return run


@pytest.fixture(scope="module")
def marn_run(dataset, tmp_path_factory) -> Path:
    """A MARN run of two steps (4 training images, batches of 2), one crop per image at 1 spp."""
    run = tmp_path_factory.mktemp("flags_marn") / "run"
    assert main(["marn", "--data", str(dataset), "--out", str(run), "--epochs", "1", "--batch-size", "2",
                 "--workers", "0", "--crop-size", "64", "--crops-per-image", "1", "--spp", "1",
                 "--flow-freeze-epochs", "0", "--no-progress"]) == 0  # fmt: skip
    return run


@pytest.fixture
def oracle_ppn_run(dataset, ppn_run, monkeypatch) -> Path:
    """ppn_run, whose network eval (train.run.evaluate_run, train.run.refine_eval) loads as the perfect predictor."""
    from ppn_oracle import oracle_ppn

    from train.data.streams import make_loader
    from train.run import evaluate_run, refine_eval

    real_load_run = refine_eval.load_run

    def load_run(run_dir, *args, **kwargs):
        loaded = real_load_run(run_dir, *args, **kwargs)
        if Path(run_dir) != ppn_run:
            return loaded
        kwargs = loaded.settings.loader_kwargs(train=False, max_objects=int(loaded.meta["max_objects"]))
        batches = list(make_loader(str(dataset), split="val", input_size=loaded.method.input_size, **kwargs))
        method, _, _ = oracle_ppn(batches, dataset / "models", 200)  # eval's loader gives the same batches
        return dataclasses.replace(loaded, method=method)

    monkeypatch.setattr(evaluate_run, "load_run", load_run)
    monkeypatch.setattr(refine_eval, "load_run", load_run)
    return ppn_run


def _val_gt_mm(dataset: Path) -> dict[tuple[int, int], list[np.ndarray]]:
    """(scene_id, im_id) -> the stored cam_t_m2c (mm) of each instance, for the val shard's images."""
    (entry,) = [e for e in dataset_shards(dataset) if e.split == "val"]
    return {(entry.index, position): [np.asarray(g["cam_t_m2c"]) for g in json.loads(fields["gt.json"])]
            for position, (_, fields) in enumerate(iter_shard(entry.path))}  # fmt: skip


def _report_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _check_report(report: dict) -> None:
    """A train.evaluation.metrics.build_report result: the overall and the per-class tables."""
    assert set(report["overall"]) == {"class_mean", "pooled"} and report["per_class"]
    assert report["overall"]["class_mean"]["n"] >= 1
    assert [row["class_name"] for row in report["per_class"]] == ["die"]


def _check_bop_results(path: Path) -> list[dict]:
    """BOP's bop19 results CSV: the header, then rows of the val shard's images and the die's obj_id."""
    text = path.read_text()
    assert text.split("\n")[0] == BOP_HEADER
    rows = load_bop_results(path)
    for row in rows:
        assert row["scene_id"] == VAL_SHARD and 0 <= row["im_id"] < 4 and row["obj_id"] == 1 and row["time"] >= 0
    return rows


def _check_iteration_outputs(json_path: Path, iterations: int, eval_dir: Path) -> dict:
    """--json's report by iteration (0..K, each named) and its CSV; the same as eval_dir/refine_report.json."""
    document = json.loads(json_path.read_text())
    assert document["refine_iterations"] == iterations
    assert [entry["iteration"] for entry in document["iterations"]] == list(range(iterations + 1))
    for entry in document["iterations"]:
        _check_report(entry)
    assert json.loads((eval_dir / "refine_report.json").read_text()) == document
    rows = _report_csv(json_path.with_suffix(".csv"))
    assert [r["iteration"] for r in rows] == [str(k) for k in range(iterations + 1) for _ in range(3)]
    assert [r["class_name"] for r in rows[:3]] == ["die", "MEAN", "ALL"]
    for k, entry in enumerate(document["iterations"]):  # each iteration's rows are its own report's
        assert rows[3 * k]["add_s_10pct"] == str(entry["per_class"][0]["add_s_10pct"])
    assert (eval_dir / "refine_report.csv").read_text() == json_path.with_suffix(".csv").read_text()
    return document


@pytest.mark.slow
def test_plain_eval_writes_the_json_report_its_csv_and_the_bop_results(dataset, oracle_ppn_run, tmp_path):
    out = tmp_path / "out"
    assert main(["eval", "--run", str(oracle_ppn_run), "--data", str(dataset), "--no-progress",
                 "--json", str(out / "report.json"), "--bop-results", str(tmp_path / "bop.csv")]) == 0  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    _check_report(report)
    assert [r["class_name"] for r in _report_csv(out / "report.csv")] == ["die", "MEAN", "ALL"]
    rows = _check_bop_results(tmp_path / "bop.csv")
    assert len(rows) == report["overall"]["pooled"]["n_rot"] >= 1  # every detection, each a matched instance


@pytest.mark.slow
def test_refining_a_marn_runs_perturbed_ground_truth_writes_every_iteration_and_the_last_as_bop_results(
    dataset, marn_run, tmp_path, capsys
):
    json_path, bop = tmp_path / "refine.json", tmp_path / "refine_bop.csv"
    assert main(["eval", "--run", str(marn_run), "--data", str(dataset), "--refine", "2", "--no-progress",
                 "--json", str(json_path), "--bop-results", str(bop)]) == 0  # fmt: skip
    document = _check_iteration_outputs(json_path, 2, marn_run / "eval")
    rows = _check_bop_results(bop)
    n = document["iterations"][0]["overall"]["class_mean"]["n"]
    assert len(rows) == n  # one row per refined instance, given (score 1), not detected
    assert all(r["score"] == 1.0 for r in rows)
    assert f"BOP results after iteration 2: {n} poses -> {bop}" in capsys.readouterr().out


@pytest.mark.slow
def test_refining_ppn_detections_with_a_marn_run_writes_every_iteration_and_the_last_as_bop_results(
    dataset, oracle_ppn_run, marn_run, tmp_path, capsys
):
    json_path, bop = tmp_path / "refined.json", tmp_path / "refined_bop.csv"
    command = ["eval", "--run", str(oracle_ppn_run), "--marn", str(marn_run), "--data", str(dataset), "--refine", "1"]
    assert main([*command, "--no-progress", "--json", str(json_path), "--bop-results", str(bop)]) == 0
    document = _check_iteration_outputs(json_path, 1, oracle_ppn_run / "eval" / "refined")
    rows = _check_bop_results(bop)  # every detection after one step, with PPN's score
    assert len(rows) == document["iterations"][0]["overall"]["pooled"]["n_rot"] >= 1
    assert all(r["score"] > 0.99 for r in rows)  # the oracle's confidence, sigmoid(8)
    gt = _val_gt_mm(dataset)
    for r in rows:  # a pose refined once from the truth: t in mm within 2 mm of one of its image's instances
        assert min(np.abs(r["t"][:, 0] - t).max() for t in gt[r["scene_id"], r["im_id"]]) < 2.0
    assert f"BOP results after iteration 1: {len(rows)} poses -> {bop}" in capsys.readouterr().out


REFUSED = [
    (["marn", "--data", "D", "--out", "R", "--pose-loss", "coupled"], ["--pose-loss", "marn"]),
    (["marn", "--data", "D", "--out", "R", "--val", "V", "--val-every", "2"], ["--val-every 2", "marn"]),
    (["ppn", "--data", "D", "--out", "R", "--val-every", "3"], ["--val-every 3", "--val"]),
    (["e2e", "--data", "D", "--out", "R", "--val-every", "1"], ["--val-every 1", "--val"]),
    (["ppn", "--data", "D", "--out", "R", "--crop-size", "32"], ["--crop-size", "--rotation-head grid"]),
    (["ppn", "--data", "D", "--out", "R", "--crop-size", "32", "--crop-schedule", "run"],
     ["--crop-size and --crop-schedule", "--rotation-head grid"]),
    (["ppn", "--online", "S.yaml", "--out", "R", "--on-error", "skip"], ["--on-error", "--online", "--val"]),
    (["eval", "--run", "R", "--data", "D", "--marn", "M"], ["--marn", "--refine"]),
    (["e2e", "--data", "D", "--out", "R", "--from-ppn", "P", "--weights", "W.pt"], ["--weights", "--from-ppn"]),
    (["e2e", "--data", "D", "--out", "R", "--from-ppn", "P", "--from-marn", "M", "--config", "full"],
     ["--config", "--from-ppn and --from-marn"]),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "names"), REFUSED, ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_an_option_the_combination_would_drop_is_refused_with_exit_2_naming_it(argv, names, tmp_path, capsys):
    with pytest.raises(SystemExit) as stopped:
        main([a if a not in ("D", "R", "V", "M", "P") else str(tmp_path / a) for a in argv])
    assert stopped.value.code == 2
    err = capsys.readouterr().err
    assert f"python -m train {argv[0]}: error:" in err
    for name in names:
        assert name in err
    assert not (tmp_path / "R").exists()  # refused before anything is written


ACCEPTED = [
    ["marn", "--data", "D", "--out", "R", "--val", "V", "--val-every", "0"],
    ["ppn", "--data", "D", "--out", "R", "--val", "V", "--val-every", "2", "--pose-loss", "coupled"],
    ["e2e", "--data", "D", "--out", "R", "--pose-loss", "coupled", "--val-every", "0"],
    ["ppn", "--data", "D", "--out", "R", "--rotation-head", "crop", "--crop-size", "32", "--crop-schedule", "run"],
    ["ppn", "--online", "S.yaml", "--val", "V", "--out", "R", "--on-error", "skip"],
    ["eval", "--run", "R", "--data", "D", "--marn", "M", "--refine", "1", "--json", "F.json", "--bop-results", "F"],
    ["eval", "--run", "R", "--data", "D", "--refine", "2", "--json", "F.json", "--bop-results", "F.csv"],
    ["e2e", "--data", "D", "--out", "R", "--from-marn", "M", "--weights", "W.pt", "--config", "full"],
    ["e2e", "--data", "D", "--out", "R", "--from-ppn", "P", "--config", "full"],
]


@pytest.mark.parametrize("argv", ACCEPTED, ids=" ".join)
def test_an_option_the_combination_uses_is_accepted(argv):
    assert _flag_conflicts(_parser().parse_args(argv)) is None


def test_the_ppn_crop_size_default_and_the_settings_defaults_are_what_the_help_says():
    from train.__main__ import PPN_CROP_SIZE, _ppn_options
    from train.run.run_folder import TrainSettings

    args = _parser().parse_args(["ppn", "--data", "D", "--out", "R", "--rotation-head", "crop"])
    assert _ppn_options(args)["crop_size"] == PPN_CROP_SIZE == 64
    defaults = TrainSettings()
    assert f"default {defaults.val_every}" in " ".join(_parser().command_parsers["ppn"].format_help().split())


def test_resuming_an_e2e_run_with_other_source_runs_or_iterations_is_refused_naming_them(tmp_path, capsys):
    run = tmp_path / "e2e"
    run.mkdir()
    config = {"init": {"ppn": str(tmp_path / "ppn"), "marn": str(tmp_path / "marn")}, "refine_iterations": 2}
    (run / "run.json").write_text(json.dumps({"method": "e2e", "method_config": config}))
    args = ["e2e", "--data", str(tmp_path), "--out", str(run), "--no-progress"]
    assert main([*args, "--from-ppn", str(tmp_path / "other"), "--refine-iterations", "3"]) == 2
    err = capsys.readouterr().err
    assert "other E2E options (from_ppn: " in err and "refine_iterations: 2 -> 3" in err
    assert "from_marn" not in err  # options not given are not compared: the run keeps its own
