"""Detection rates: the radius gate (train.evaluation.matching.detected_flags), its record fields and report columns."""

from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from batch_factory import instance_batch

from train.data.objects import ObjectClass, ObjectSet
from train.data.pose_stats import pose_statistics
from train.evaluation import metrics as M
from train.evaluation.evaluate import evaluate_model, instance_records
from train.evaluation.matching import apparent_radius_px, detected_flags, match_detections, within_radius
from train.method import Detection

# fx != fy: the radius uses sqrt(fx * fy) = 600 px, which neither fx nor fy alone gives.
K = np.array([[400.0, 0.0, 320.0], [0.0, 900.0, 240.0], [0.0, 0.0, 1.0]])
T_A = np.array([0.0, 0.0, 0.5])  # class 0, centre (320, 240); diameter 0.1 m -> radius 0.5*600*0.1/0.5 = 60 px
T_B = np.array([0.2, 0.0, 0.5])  # class 1, centre (480, 240); diameter 0.05 m -> radius 30 px
DIAMETERS = [0.1, 0.05]


def at_pixel(u: float, v: float, k: int, z: float = 0.7) -> Detection:
    """A detection of class k whose t projects (with K) to pixel (u, v), at depth z metres."""
    t = torch.tensor([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], dtype=torch.float64)
    return Detection(k, 0.9, torch.eye(3), t, (0, 0))


# A: its own class 55 px below it (inside 60 px; outside fx's 40 px). B: its own class 35 px to the
# right (inside fy's 45 px, outside 30 px: matched, not detected), a class-0 detection 20 px left of it.
DETS = [at_pixel(320.0, 295.0, 0), at_pixel(515.0, 240.0, 1), at_pixel(460.0, 240.0, 0)]


def test_apparent_radius_is_half_the_projected_diameter_with_sqrt_fx_fy():
    assert apparent_radius_px(K, T_A, 0.1) == pytest.approx(60.0)
    assert apparent_radius_px(K, T_B, 0.05) == pytest.approx(30.0)
    assert apparent_radius_px(K, np.array([0.0, 0.0, 1.0]), 0.1) == pytest.approx(30.0)  # twice as far: half
    with pytest.raises(ValueError, match="t_z must be > 0"):
        apparent_radius_px(K, np.array([0.0, 0.0, 0.0]), 0.1)


def test_within_radius_compares_projected_centres_not_depths():
    assert within_radius(K, T_A, DETS[0].t.numpy(), 0.1)  # 55 px <= 60 px, at another depth
    assert not within_radius(K, T_B, DETS[1].t.numpy(), 0.05)  # 35 px > 30 px
    assert within_radius(K, T_B, DETS[2].t.numpy(), 0.05)  # 20 px


def test_flags_gate_the_own_class_match_and_match_any_class_on_a_hand_case():
    assert match_detections([0, 1], [T_A, T_B], DETS, K) == [0, 1]  # B keeps its far match (its pose errors)
    detected, any_class = detected_flags([0, 1], [T_A, T_B], DIAMETERS, DETS, K)
    assert detected == [True, False]  # B's own-class detection is 35 px off, outside its 30 px
    assert any_class == [True, True]  # the class-0 detection 20 px from B counts for "any class"


def test_any_class_uses_each_detection_once_nearest_first_so_neither_flag_implies_the_other():
    # B moved to centre (380, 240), radius 30 px. One class-0 detection at (370, 240): 50 px from A (inside
    # its 60), 10 px from B. Own class: A's, detected. Any class: B is nearer and takes it; A is left with none.
    t_b = np.array([0.075, 0.0, 0.5])
    dets = [at_pixel(370.0, 240.0, 0)]
    assert detected_flags([0, 1], [T_A, t_b], DIAMETERS, dets, K) == ([True, False], [False, True])
    # A second class-1 detection 5 px from B: the any-class matching now gives B that one, A the first.
    dets.append(at_pixel(385.0, 240.0, 1))
    assert detected_flags([0, 1], [T_A, t_b], DIAMETERS, dets, K) == ([True, True], [True, True])


def test_no_detections_gives_false_flags():
    assert detected_flags([0, 1], [T_A, T_B], DIAMETERS, [], K) == ([False, False], [False, False])


# --------------------------------------------------------------------------- records, evaluate_model


def objects() -> ObjectSet:
    pts = np.array([[x, y, z] for x in (-0.02, 0.03) for y in (-0.01, 0.012) for z in (-0.005, 0.007)], np.float32)

    def cls(obj_id: int, name: str, diameter: float) -> ObjectClass:
        return ObjectClass(obj_id, name, diameter, False, pts, pts, np.zeros((0, 4, 4)))

    return ObjectSet((cls(1, "ape", DIAMETERS[0]), cls(2, "bee", DIAMETERS[1])))


def test_instance_records_carry_the_flags_only_when_given():
    objs, gt = objects(), [(np.eye(3), T_A), (np.eye(3), T_B)]
    estimates = [(np.eye(3), T_A), (np.eye(3), T_B)]
    recs = instance_records(objs, K, [1, 2], gt, estimates, None, "k", ([True, False], [True, True]))
    assert [(r["detected"], r["detected_any_class"]) for r in recs] == [(True, True), (False, True)]
    assert recs[1]["add_m"] == pytest.approx(0.0)  # the flag gates nothing else
    plain = instance_records(objs, K, [1, 2], gt, estimates)
    assert all("detected" not in r and "detected_any_class" not in r for r in plain)


class StubMethod:
    """The Method interface evaluate_model uses: the same detections for every image."""

    def __init__(self, detections: list[Detection]):
        self.detections = detections

    def predict(self, images: torch.Tensor, K_in: torch.Tensor) -> SimpleNamespace:
        return SimpleNamespace(detections=[list(self.detections) for _ in range(images.shape[0])])

    def predicted_classes(self, prediction, index, K_in, translations):
        return None


def test_evaluate_model_fills_the_flags_from_the_input_K():
    batch = instance_batch(
        torch.as_tensor(K)[None],
        torch.tensor([[1, 2]]),
        torch.eye(3).expand(1, 2, 3, 3).clone(),
        torch.as_tensor(np.stack([T_A, T_B]), dtype=torch.float32)[None],
        torch.ones(1, 2, dtype=torch.bool),
        image=torch.zeros(1, 3, 8, 8),
        key=["000000_000000"],
        K_source=torch.as_tensor(K)[None] * torch.tensor([2.0, 2.0, 1.0])[None, :, None],
    )
    stats = pose_statistics([(1, np.eye(3), T_A), (2, np.eye(3), T_B)])
    records, base = evaluate_model(StubMethod(DETS), [batch], objects(), stats, progress=False)
    assert [(r["detected"], r["detected_any_class"]) for r in records] == [(True, True), (False, True)]
    assert records[1]["add_m"] is not None  # B's far own-class match keeps its pose errors
    assert all("detected" not in r for r in base)  # the baseline detects nothing
    report = M.build_report(records)
    assert report["overall"]["pooled"]["detected_pct"] == pytest.approx(50.0)
    assert M.build_report(base)["overall"]["pooled"]["detected_pct"] is None


# --------------------------------------------------------------------------- report


def flag_records() -> list[dict]:
    base = dict(symmetric=False, diameter=0.1, add_m=0.001, adds_m=None, proj2d_px=1.0)
    return [
        dict(base, class_name="ape", obj_id=1, detected=True, detected_any_class=True),
        dict(base, class_name="ape", obj_id=1, detected=False, detected_any_class=True),
        dict(base, class_name="ape", obj_id=1, detected=False, detected_any_class=False),
        dict(base, class_name="ape", obj_id=1, detected=True, detected_any_class=True),
        dict(base, class_name="bee", obj_id=2, detected=False, detected_any_class=True),
    ]


def test_report_gives_detected_percentages_per_class_mean_and_pooled():
    report = M.build_report(flag_records())
    ape, bee = report["per_class"]
    assert (ape["detected_pct"], ape["detected_any_class_pct"]) == pytest.approx((50.0, 75.0))
    assert (bee["detected_pct"], bee["detected_any_class_pct"]) == pytest.approx((0.0, 100.0))
    mean = report["overall"]["class_mean"]
    assert (mean["detected_pct"], mean["detected_any_class_pct"]) == pytest.approx((25.0, 87.5))
    pooled = report["overall"]["pooled"]
    assert (pooled["detected_pct"], pooled["detected_any_class_pct"]) == pytest.approx((40.0, 80.0))


def test_report_without_the_flags_gives_none_and_dashes():
    recs = [{k: v for k, v in r.items() if not k.startswith("detected")} for r in flag_records()]
    report = M.build_report(recs)
    for row in [*report["per_class"], *report["overall"].values()]:
        assert row["detected_pct"] is None and row["detected_any_class_pct"] is None
    header = next(line for line in M.format_report(report).splitlines() if line.startswith("Objects"))
    assert "Detected" in header and "Det(any)" in header


def test_detected_columns_are_printed_and_written(tmp_path):
    report = M.build_report(flag_records())
    text = M.format_report(report)
    header = next(line for line in text.splitlines() if line.startswith("Objects"))
    ape = next(line for line in text.splitlines() if line.startswith("ape"))
    # right-aligned: each value ends where its header ends
    assert ape[: header.index("Detected") + len("Detected")].endswith("50.00")
    assert ape[: header.index("Det(any)") + len("Det(any)")].endswith("75.00")
    overall = text.split("Per class")[0]
    assert next(line for line in overall.splitlines() if line.startswith("ALL")).split()[7:9] == ["40.00", "80.00"]
    M.write_report(report, tmp_path / "r.json", tmp_path / "r.csv")
    rows = list(csv.DictReader((tmp_path / "r.csv").open()))
    assert [r["class_name"] for r in rows] == ["ape", "bee", "MEAN", "ALL"]
    assert [float(r["detected_pct"]) for r in rows] == pytest.approx([50.0, 0.0, 25.0, 40.0])
    assert [float(r["detected_any_class_pct"]) for r in rows] == pytest.approx([75.0, 100.0, 87.5, 80.0])
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["overall"]["pooled"]["detected_any_class_pct"] == pytest.approx(80.0)
    assert doc["per_class"][1]["detected_pct"] == 0.0
