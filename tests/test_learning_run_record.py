"""bench/learning_run.py records a two-stage PPN run: one section per dataset and budget, issue 26's
targets met or missed, the per-class table, the diagnostics and the loss terms' chance levels."""

from __future__ import annotations

import csv
import json
import math

import pytest

from bench.learning_run import TARGETS, chance_levels, main, targets_for, two_stage_section

CLASSES = ("lion_parent", "lion_child")


def _row(name, **values):
    row = {"class_name": name, "n": 10, "add_s_10pct": 20.0, "add_s_auc": 50.0, "proj2d_5px": 30.0,
           "detected_pct": 85.0, "detected_any_class_pct": 95.0, "class_acc": 55.0, "rot_median_deg": 40.0}  # fmt: skip
    row.update(values)
    return row


def _fake_run(root, max_minutes=15.0, epochs=20):
    """A two-stage run folder with the fields bench/learning_run.py reads (two classes, no checkpoint)."""
    (root / "eval").mkdir(parents=True, exist_ok=True)
    meta = {
        "class_names": list(CLASSES), "method": "ppn", "torch": "2.x", "threads": 2, "train_samples": 100,
        "val": "VAL", "world_size": 1,
        "method_config": {"design": "two_stage", "name": "cpu", "anchors": 0, "num_classes": 2},
        "settings": {"config": "cpu", "epochs": epochs, "max_minutes": max_minutes, "batch_size": 16, "lr": 0.001,
                     "seed": 0, "num_workers": 1, "val_every": 1, "augment": True, "pose_loss": "disentangled",
                     "checkpoint_every": 200, "weights": None, "lr_warmup_steps": 50, "lr_final_fraction": 0.1},
        "step_timing": {"data_wait_share": 0.25, "seconds_per_step_mean": 2.5, "seconds_per_step_median": 2.0,
                        "steps": 40},
    }  # fmt: skip
    (root / "run.json").write_text(json.dumps(meta))
    fields = ["kind", "step", "epoch", "elapsed_s", "loss", "class", "rot", "recall_p99"]
    with (root / "log.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerow({"kind": "train", "step": 10, "epoch": 0, "elapsed_s": 30, "loss": 9.5, "class": 0.7,
                    "rot": 6.9, "recall_p99": 0.02})  # fmt: skip
        w.writerow({"kind": "train", "step": 50, "epoch": 3, "elapsed_s": 120, "loss": 4.25, "class": 0.3,
                    "rot": 5.5, "recall_p99": 0.6})  # fmt: skip
        w.writerow({"kind": "val", "step": 50, "epoch": 3, "elapsed_s": 130})
    per_class = [_row(CLASSES[0]), _row(CLASSES[1], detected_pct=75.0)]
    mean = _row("MEAN", detected_pct=80.0)
    report = {
        "per_class": per_class,
        "overall": {"class_mean": mean},
        "confusion": {"parent_child": [{"parent": CLASSES[0], "child": CLASSES[1], "n_parent": 10, "n_child": 10,
                                        "parent_as_child": 30.0, "child_as_parent": 10.0}]},
    }  # fmt: skip
    (root / "eval" / "report.json").write_text(json.dumps(report))
    base = {"class_name": "MEAN", "n": 20, "add_s_10pct": 0.0, "add_s_auc": 7.5, "proj2d_5px": 0.0,
            "rot_median_deg": 120.0}  # fmt: skip
    (root / "eval" / "baseline.json").write_text(json.dumps({"per_class": [], "overall": {"class_mean": base}}))
    for name in ("records.csv", "baseline_records.csv"):
        (root / "eval" / name).write_text("class_name,add_m\nlion_parent,0.01\n")
    crop = {"rotation": {"median_deg": 33.5, "within_15_pct": 10.0, "within_30_pct": 40.0, "within_45_pct": 60.0},
            "rotation_sym": {"median_deg": 30.5, "within_15_pct": 10.0, "within_30_pct": 45.0, "within_45_pct": 65.0},
            "class_accuracy_pct": 77.5}  # fmt: skip
    pooled = {"n": 20, "gt_crop": crop, "stage1_crop": {**crop, "class_accuracy_pct": 66.5},
              "depth": {"stage1": {"median_abs_mm": 41.5, "median_rel_pct": 9.0},
                        "residual": {"median_abs_mm": 12.5, "median_rel_pct": 3.0}}}  # fmt: skip
    diagnostics = {"images": 5, "min_crop_visib": 0.3, "n": 20, "pooled": pooled, "per_class": {}}
    (root / "eval" / "diagnostics.json").write_text(json.dumps(diagnostics))
    return root


def _table_row(text, label):
    rows = [line for line in text.splitlines() if line.startswith(f"| {label} |")]
    assert len(rows) == 1, (label, rows)
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def test_a_two_stage_run_gets_its_budget_section_with_targets_met_and_missed(tmp_path, capsys):
    run = _fake_run(tmp_path / "run")
    out = tmp_path / "BENCHMARKS.md"
    out.write_text("# Benchmarks\n\n## Learning run: tiny PPN on rendered animal toys (bench/learning_run.py)\n\nold\n")
    main(["--run", str(run), "--dataset", "animal_toys", "--out", str(out)])
    text = out.read_text()
    heading = "## Learning run: two-stage PPN (--size cpu), animal_toys, 15 min (bench/learning_run.py)"
    assert heading in text
    assert "old" in text  # the grid run's section stays
    # the defaults left out
    assert "`python -m train ppn --data DATA --val VAL --out RUN --max-minutes 15`;" in text
    assert "50 steps (800 images, 4 epochs) in 2.0 min" in text and "25.0% of it waiting for data" in text
    table = text.split("two-stage PPN (--size cpu)")[1].split("Which stage")[0]  # the Table 3.9 layout
    # 15 min: detected >= 80 (80.0: met), class accuracy >= 60 (55: missed), rotation <= 60 (40: met)
    assert _table_row(table, "detected (a detection of its class within half its apparent size)")[1:] == [
        "80.0", "-", "-", "met (>= 80)"]  # fmt: skip
    assert _table_row(table, "class accuracy")[1:] == ["55.0", "-", "81.2", "missed (>= 60)"]
    assert _table_row(table, "median rotation error (deg)")[1:] == ["40.0", "120.0", "-", "met (<= 60)"]
    assert _table_row(table, "2D-Proj < 5 px")[-1] == ""  # no target there
    assert "2 of 3 met" in text
    # per class, with the method's Table 3.10 figures
    assert _table_row(text, "lion_child") == ["lion_child", "20.0", "50.0", "30.0", "55.0", "75.0", "95.0", "40.0",
                                              "78.5 / 69.2 / 78.2"]  # fmt: skip
    assert _table_row(text, "class accuracy (%)")[1:] == ["77.5", "66.5"]
    assert _table_row(text, "median abs error (mm)")[1:] == ["41.5", "12.5"]
    curve = text.split("Training curve")[1]
    assert _table_row(curve, "class")[1:] == ["0.700 (10)", "0.300 (50)", f"{math.log(2):.3f} (ln 2)"]
    assert _table_row(curve, "rot")[-1] == f"{math.log(1024):.3f} (ln 1024)"
    assert _table_row(curve, "recall_p99")[-1] == "0.010"
    assert _table_row(curve, "loss")[-1] == "-"
    assert "| lion_parent / lion_child | 30.0% | 10.0% | 10, 10 |" in text
    assert heading in capsys.readouterr().out

    # another budget of the same dataset: a second section; the same budget again: replaced in place
    run60 = _fake_run(tmp_path / "run60", max_minutes=60.0, epochs=400)
    main(["--run", str(run60), "--dataset", "animal_toys", "--out", str(out)])
    main(["--run", str(run), "--dataset", "animal_toys", "--out", str(out)])
    text = out.read_text()
    assert text.count(heading) == 1
    assert text.count("## Learning run: two-stage PPN (--size cpu), animal_toys, 60 min (bench/learning_run.py)") == 1
    assert text.count("## Learning run: two-stage PPN") == 2
    sixty = text.split("animal_toys, 60 min")[1].split("\n## ")[0]
    # 60 min: detected >= 90 (80: missed), rotation <= 30 (40: missed)
    assert _table_row(sixty.split("Which stage")[0], "median rotation error (deg)")[-1] == "missed (<= 30)"
    assert "0 of 3 met" in sixty
    assert "--max-minutes 60 --epochs 400`" in sixty


def test_a_budget_without_targets_has_no_target_column(tmp_path):
    _, lines = two_stage_section(_fake_run(tmp_path / "run", max_minutes=15.0), "dice")
    text = "\n".join(lines)
    assert "dice, 15 min" in text
    assert "issue 26" not in text and "met (" not in text and "missed" not in text
    assert text.count("| ---: | ---: | ---: |\n") >= 1 and "| --- | ---: | ---: | ---: |\n" in text


def test_targets_by_dataset_and_budget():
    assert targets_for("dice", 2) == TARGETS[("dice", 3)] == {"detected_pct": (">=", 80.0)}
    assert targets_for("dice", 60)["add_s_auc"] == (">", 69.2)
    assert targets_for("animal_toys", 60)["class_acc"] == (">=", 81.2)
    assert targets_for("dice", 15) == {} and targets_for("animal_toys", 3) == {} and targets_for("dice", None) == {}


@pytest.mark.parametrize(
    ("config", "classes", "anchors"), [({"anchors": 0}, 1, 4096), ({"anchors": 0}, 2, 1024), ({"anchors": 512}, 3, 512)]
)
def test_chance_levels(config, classes, anchors):
    from train.ppn.two_stage_network import TwoStageConfig

    levels = chance_levels(config, classes)
    assert levels == pytest.approx({"class": math.log(classes), "rot": math.log(anchors), "recall_p99": 0.01})
    # the anchors the model has (TwoStageConfig's default when 0)
    assert TwoStageConfig(num_classes=classes, anchors=config["anchors"]).anchor_count == anchors
