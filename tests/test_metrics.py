"""train.evaluation.metrics: hand-computed ADD / ADD-S / 2D-Proj / AUC cases, brute-force checks, the report builder."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from train.evaluation import metrics as M

K = np.array([[600.0, 0.0, 320.0], [0.0, 580.0, 240.0], [0.0, 0.0, 1.0]])
I3 = np.eye(3)
BOX_HALF = (0.03, 0.02, 0.01)


def box_corners(a=BOX_HALF[0], b=BOX_HALF[1], c=BOX_HALF[2]):
    """The 8 corners (+-a, +-b, +-c): a point set symmetric under 180 deg about z."""
    return np.array([[sx * a, sy * b, sz * c] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])


def rot_z(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def brute_add(R_est, t_est, R_gt, t_gt, pts):
    return np.mean([np.linalg.norm((R_gt @ x + t_gt) - (R_est @ x + t_est)) for x in pts])


def brute_adds(R_est, t_est, R_gt, t_gt, pts):
    gt = pts @ R_gt.T + t_gt
    est = pts @ R_est.T + t_est
    dists = np.sqrt(((gt[:, None, :] - est[None, :, :]) ** 2).sum(-1))  # full (M, M) pairwise
    return dists.min(axis=1).mean()


def brute_proj(R_est, t_est, R_gt, t_gt, pts, K):
    def project(R, t):
        cam = pts @ R.T + t
        return np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], 1)

    return np.linalg.norm(project(R_est, t_est) - project(R_gt, t_gt), axis=1).mean()


def exact_step_area(errors, max_threshold=0.1):
    """Exact normalised area under acc(th) = #(e <= th) / n over [0, max_threshold]."""
    e = np.asarray(errors, float)
    return sum(max(0.0, max_threshold - x) for x in e if np.isfinite(x)) / (len(e) * max_threshold)


# --------------------------------------------------------------------------- ADD / ADD-S


def test_x_shift_gives_add_equal_to_shift_and_adds_at_most_shift():
    pts = box_corners()
    t_gt = np.array([0.0, 0.0, 0.5])
    d = 0.007
    t_est = t_gt + [d, 0.0, 0.0]
    assert M.add(I3, t_est, I3, t_gt, pts) == pytest.approx(d, abs=1e-12)
    assert M.adds(I3, t_est, I3, t_gt, pts) <= d + 1e-12


def test_half_turn_about_symmetry_axis_gives_zero_adds_and_hand_computed_add():
    a, b, _ = BOX_HALF
    pts = box_corners()
    t = np.array([0.01, -0.02, 0.6])
    R_est = rot_z(180.0)
    # (x, y, z) -> (-x, -y, z): every corner moves by ||(2x, 2y, 0)|| = 2 sqrt(a^2 + b^2).
    assert M.add(R_est, t, I3, t, pts) == pytest.approx(2 * math.hypot(a, b), abs=1e-12)
    assert M.adds(R_est, t, I3, t, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.add_or_adds(R_est, t, I3, t, pts, symmetric=True) == pytest.approx(0.0, abs=1e-12)
    assert M.add_or_adds(R_est, t, I3, t, pts, symmetric=False) == pytest.approx(2 * math.hypot(a, b), abs=1e-12)


def test_add_and_adds_match_brute_force_on_random_poses():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, size=(500, 3))
    for _ in range(5):
        R_gt, R_est = random_rotation(rng), random_rotation(rng)
        t_gt = rng.uniform(-0.1, 0.1, 3) + [0, 0, 0.7]
        t_est = t_gt + rng.normal(scale=0.01, size=3)
        assert M.add(R_est, t_est, R_gt, t_gt, pts) == pytest.approx(brute_add(R_est, t_est, R_gt, t_gt, pts), abs=1e-9)
        assert M.adds(R_est, t_est, R_gt, t_gt, pts) == pytest.approx(
            brute_adds(R_est, t_est, R_gt, t_gt, pts), abs=1e-9
        )


def test_batched_add_and_adds_equal_unbatched():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.05, 0.05, size=(200, 3))
    n = 4
    R_gt = np.stack([random_rotation(rng) for _ in range(n)])
    R_est = np.stack([random_rotation(rng) for _ in range(n)])
    t_gt = rng.uniform(-0.1, 0.1, (n, 3)) + [0, 0, 0.7]
    t_est = t_gt + rng.normal(scale=0.01, size=(n, 3))
    add_b = M.add_batch(R_est, t_est, R_gt, t_gt, pts)
    adds_b = M.adds_batch(R_est, t_est, R_gt, t_gt, pts)
    assert add_b.shape == adds_b.shape == (n,)
    for i in range(n):
        assert add_b[i] == pytest.approx(M.add(R_est[i], t_est[i], R_gt[i], t_gt[i], pts), abs=1e-12)
        assert adds_b[i] == pytest.approx(M.adds(R_est[i], t_est[i], R_gt[i], t_gt[i], pts), abs=1e-12)
        assert adds_b[i] <= add_b[i] + 1e-12


def test_bad_shapes_raise_value_errors_quoting_the_shape():
    with pytest.raises(ValueError, match=r"R_est must be 3x3, got \(2, 2\)"):
        M.add(np.eye(2), np.zeros(3), I3, np.zeros(3), box_corners())
    with pytest.raises(ValueError, match=r"points must be \(M, 3\)"):
        M.adds(I3, np.zeros(3), I3, np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="K must be 3x3"):
        M.proj2d(I3, [0, 0, 1], I3, [0, 0, 1], box_corners(), np.eye(2))


# --------------------------------------------------------------------------- 2D-Proj


def test_proj2d_of_x_shift_at_depth_z_is_fx_d_over_z():
    pts = np.array([[x, y, 0.0] for x in (-0.02, 0.0, 0.03) for y in (-0.01, 0.02)])  # all at the object's depth
    z, d = 0.8, 0.004
    err = M.proj2d(I3, [d, 0.0, z], I3, [0.0, 0.0, z], pts, K)
    assert err == pytest.approx(K[0, 0] * d / z, abs=1e-9)


def test_proj2d_matches_brute_force_on_random_poses():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.05, 0.05, size=(300, 3))
    R_gt, R_est = random_rotation(rng), random_rotation(rng)
    t_gt, t_est = np.array([0.02, -0.01, 0.7]), np.array([0.03, -0.015, 0.72])
    assert M.proj2d(R_est, t_est, R_gt, t_gt, pts, K) == pytest.approx(
        brute_proj(R_est, t_est, R_gt, t_gt, pts, K), abs=1e-9
    )


def test_proj2d_takes_the_minimum_over_symmetries():
    pts = box_corners()
    t = np.array([0.0, 0.01, 0.6])
    S = np.eye(4)
    S[:3, :3] = rot_z(180.0)
    R_gt = rot_z(20.0)
    R_est = R_gt @ S[:3, :3]  # the GT pose composed with the symmetry: an equivalent pose
    without = M.proj2d(R_est, t, R_gt, t, pts, K)
    assert without > 10.0
    assert M.proj2d(R_est, t, R_gt, t, pts, K, symmetries=[S]) == pytest.approx(0.0, abs=1e-9)
    # An unrelated symmetry never makes things worse than the identity (always included).
    S_other = np.eye(4)
    S_other[:3, :3] = rot_z(90.0)
    assert M.proj2d(R_est, t, R_gt, t, pts, K, symmetries=[S_other]) <= without + 1e-12


def test_proj2d_symmetry_translation_is_applied_in_the_model_frame_in_metres():
    # Box corners centred at c = (0.01, 0, 0): symmetric under a half-turn about the z axis through c.
    c = np.array([0.01, 0.0, 0.0])
    pts = box_corners() + c
    S = np.eye(4)
    S[:3, :3] = rot_z(180.0)
    S[:3, 3] = c - rot_z(180.0) @ c  # x -> Rz (x - c) + c
    R_gt, t_gt = rot_z(30.0), np.array([0.0, 0.0, 0.5])
    R_est = R_gt @ S[:3, :3]
    t_est = R_gt @ S[:3, 3] + t_gt
    assert M.proj2d(R_est, t_est, R_gt, t_gt, pts, K, symmetries=[S]) == pytest.approx(0.0, abs=1e-9)
    assert M.adds(R_est, t_est, R_gt, t_gt, pts) == pytest.approx(0.0, abs=1e-12)


# --------------------------------------------------------------------------- thresholds, accuracy


def test_thresholds_are_strict_and_treat_inf_as_wrong():
    assert M.correct_add(0.0099, 0.1) and not M.correct_add(0.1 * 0.1, 0.1) and not M.correct_add(math.inf, 0.1)
    assert list(M.correct_add(np.array([0.01, 0.03]), np.array([0.2, 0.2]))) == [True, False]
    assert M.correct_2cm(0.0199) and not M.correct_2cm(0.02)
    assert M.correct_proj2d(4.99) and not M.correct_proj2d(5.0) and M.correct_proj2d(7.0, threshold=8.0)


def test_classification_accuracy_counts_equal_labels():
    assert M.classification_accuracy([1, 2, 3, 4], [1, 2, 0, 4]) == pytest.approx(0.75)
    with pytest.raises(ValueError):
        M.classification_accuracy([1, 2], [1])


# --------------------------------------------------------------------------- AUC


def test_auc_of_all_zero_errors_is_one():
    assert M.auc_ycb([0.0, 0.0, 0.0]) == pytest.approx(1.0)


def test_auc_of_errors_beyond_threshold_or_failed_is_zero():
    assert M.auc_ycb([0.1000001, 0.5, math.inf, math.nan]) == 0.0
    assert M.auc_ycb([]) == 0.0


def test_auc_of_single_error_follows_the_toolbox_right_endpoint_rule():
    # mrec = [0, .05, .1], mpre = [0, 1, 1] -> (.05 * 1 + .05 * 1) / .1 = 1.0. The exact area would be 0.5;
    # the toolbox credits [0, .05] with the accuracy reached at .05.
    assert M.auc_ycb([0.05]) == pytest.approx(1.0)
    assert exact_step_area([0.05]) == pytest.approx(0.5)


def test_auc_of_small_list_matches_hand_computation():
    # sorted [.02, .06, .2, inf], acc [.25, .5, .75, 1]; keep .02, .06;
    # mrec = [0, .02, .06, .1], mpre = [0, .25, .5, .5] -> (.02*.25 + .04*.5 + .04*.5) / .1 = 0.45
    assert M.auc_ycb([0.2, 0.06, math.inf, 0.02]) == pytest.approx(0.45, abs=1e-12)
    # an error equal to max_threshold is kept (the toolbox drops only d > max)
    assert M.auc_ycb([0.05, 0.1]) == pytest.approx((0.05 * 0.5 + 0.05 * 1.0) / 0.1)


def test_auc_exceeds_exact_area_by_last_kept_error_over_n():
    rng = np.random.default_rng(3)
    for _ in range(5):
        e = rng.uniform(0.0, 0.15, size=37)
        e[:3] = math.inf
        kept = e[e <= 0.1]
        expected = exact_step_area(e) + kept.max() / (e.size * 0.1)
        assert M.auc_ycb(e) == pytest.approx(expected, abs=1e-12)
        assert 0.0 <= M.auc_ycb(e) <= 1.0


def test_auc_rejects_negative_errors():
    with pytest.raises(ValueError, match="errors must be >= 0"):
        M.auc_ycb([-0.01, 0.02])


# --------------------------------------------------------------------------- report


def hand_records():
    return [
        # die: symmetric, diameter 0.1 m -> ADD(-S) threshold 1 cm
        dict(class_name="die", symmetric=True, diameter=0.1, add_m=0.05, adds_m=0.005, proj2d_px=2.0, class_correct=1),
        dict(class_name="die", symmetric=True, diameter=0.1, add_m=0.08, adds_m=0.015, proj2d_px=6.0, class_correct=0),
        # zebra: asymmetric, diameter 0.2 m -> 2 cm; the second one was not detected
        dict(
            class_name="zebra", symmetric=False, diameter=0.2, add_m=0.01, adds_m=0.004, proj2d_px=1.0, class_correct=1
        ),
        dict(
            class_name="zebra", symmetric=False, diameter=0.2, add_m=None, adds_m=None, proj2d_px=None, class_correct=0
        ),
    ]


def test_report_per_class_and_overall_numbers_match_hand_computation():
    report = M.build_report(hand_records())
    die, zebra = report["per_class"]
    assert die["class_name"] == "die" and die["symmetric"] is True and die["n"] == 2
    assert die["add_s_10pct"] == pytest.approx(50.0)
    assert die["add_s_2cm"] == pytest.approx(100.0)
    assert die["add_s_auc"] == pytest.approx(97.5)  # [.005, .015]: .005*.5 + .01*1 + .085*1
    assert die["add_auc"] == pytest.approx(75.0)  # [.05, .08]: .05*.5 + .03*1 + .02*1
    assert die["proj2d_5px"] == pytest.approx(50.0)
    assert die["class_acc"] == pytest.approx(50.0)
    # zebra uses ADD (asymmetric): [.01, inf] -> .01*.5 + .09*.5
    assert (zebra["add_s_10pct"], zebra["add_s_2cm"], zebra["proj2d_5px"]) == pytest.approx((50.0, 50.0, 50.0))
    assert zebra["add_s_auc"] == pytest.approx(50.0) and zebra["add_auc"] == pytest.approx(50.0)
    mean = report["overall"]["class_mean"]
    assert mean["n"] == 4
    assert (mean["add_s_10pct"], mean["add_s_2cm"], mean["add_s_auc"], mean["add_auc"]) == pytest.approx(
        (50.0, 75.0, 73.75, 62.5)
    )
    pooled = report["overall"]["pooled"]
    assert (pooled["add_s_10pct"], pooled["add_s_2cm"], pooled["proj2d_5px"], pooled["class_acc"]) == pytest.approx(
        (50.0, 75.0, 50.0, 50.0)
    )
    assert pooled["add_s_auc"] == pytest.approx(71.25)  # [.005,.01,.015,inf]
    assert pooled["add_auc"] == pytest.approx(60.0)  # [.01,.05,.08,inf]


def test_report_without_class_labels_has_no_accuracy_and_formats_a_dash():
    recs = [{k: v for k, v in r.items() if k != "class_correct"} for r in hand_records()]
    report = M.build_report(recs)
    assert report["overall"]["pooled"]["class_acc"] is None
    assert report["overall"]["class_mean"]["class_acc"] is None
    text = M.format_report(report)
    die_line = next(line for line in text.splitlines() if line.startswith("die"))
    assert die_line.split()[-1] == "-"


def test_format_report_aligns_columns_and_lists_every_class():
    text = M.format_report(M.build_report(hand_records()))
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("Objects"))
    die = next(line for line in lines if line.startswith("die"))
    assert len(header) == len(die)  # right-aligned numbers end where their header ends
    assert (
        "97.50" in die
        and any(line.startswith("MEAN") for line in lines)
        and any(line.startswith("zebra") for line in lines)
    )


def test_write_report_round_trips_json_and_csv(tmp_path):
    report = M.build_report(hand_records())
    M.write_report(report, tmp_path / "out" / "report.json", tmp_path / "out" / "report.csv")
    assert json.loads((tmp_path / "out" / "report.json").read_text()) == report
    rows = list(csv.DictReader((tmp_path / "out" / "report.csv").open()))
    assert [r["class_name"] for r in rows] == ["die", "zebra", "MEAN", "ALL"]
    assert float(rows[0]["add_s_auc"]) == pytest.approx(97.5)


def test_report_rejects_inconsistent_symmetry_and_missing_fields():
    recs = hand_records()
    recs[1]["symmetric"] = False
    with pytest.raises(ValueError, match=r"'die'.*symmetric"):
        M.build_report(recs)
    with pytest.raises(ValueError, match=r"records\[0\]: missing field 'diameter'"):
        M.build_report([{"class_name": "die", "symmetric": True}])
    with pytest.raises(ValueError, match="no records"):
        M.build_report([])
