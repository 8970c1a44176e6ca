"""Rotation diagnostics (train.geometry.symmetry), their records and report fields, the confusion matrix: hand cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from PIL import Image

from train.data.objects import ObjectClass, ObjectSet
from train.evaluation import metrics as M
from train.evaluation.confusion import class_order, confusion_matrix, confusion_summary, parent_child_pairs
from train.evaluation.evaluate import instance_records
from train.evaluation.plot import plot_confusion
from train.geometry.symmetry import (
    class_rotation_group,
    cube_rotations,
    face_toward_camera,
    geodesic_deg,
    geometric_symmetries,
    object_rotation_group,
    rotation_error_modulo,
)

HALF = 0.008  # a 16 mm cube, as the die


def rot(axis, deg):
    """Rodrigues rotation about `axis` by `deg` degrees."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def box_surface(half=(HALF, HALF, HALF), n=12):
    """Points on a regular grid over the six faces of the box [-hx, hx] x [-hy, hy] x [-hz, hz]."""
    pts = []
    g = (np.arange(n) + 0.5) / n * 2 - 1  # cell centres in (-1, 1)
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for sign in (-1.0, 1.0):
            for a, b in itertools.product(g, g):
                p = np.zeros(3)
                p[axis], p[u], p[v] = sign * half[axis], a * half[u], b * half[v]
                pts.append(p)
    return np.array(pts)


def scalene_edges(n=60):
    """Points along the six edges of a tetrahedron with six different edge lengths: no rotation symmetry."""
    V = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.005, 0.02, 0.0], [0.007, 0.004, 0.013]])
    s = (np.arange(n) + 0.5) / n
    return np.concatenate([V[i] + s[:, None] * (V[j] - V[i]) for i, j in itertools.combinations(range(4), 2)])


def diameter(pts):
    return float(np.max(np.linalg.norm(pts[:, None] - pts[None], axis=-1)))


R_GT = rot([1.0, 2.0, 3.0], 37.0)  # an arbitrary ground-truth rotation


# --------------------------------------------------------------------------- geodesic, modulo


def test_geodesic_of_a_quarter_turn_is_90_degrees_and_batches():
    assert geodesic_deg(np.eye(3), rot([0, 0, 1], 90)) == pytest.approx(90.0)
    batch = geodesic_deg(np.stack([np.eye(3)] * 3), np.stack([rot([1, 0, 0], d) for d in (0, 45, 180)]))
    assert batch == pytest.approx([0.0, 45.0, 180.0], abs=1e-6)


def test_geodesic_is_safe_at_identity_and_half_turn_rounding():
    R = rot([0.3, -0.2, 0.9], 180.0)
    assert geodesic_deg(R * (1 + 1e-12), R) == pytest.approx(0.0, abs=1e-4)  # cos slightly above 1: no NaN
    assert geodesic_deg(np.eye(3), R * (1 + 1e-12)) == pytest.approx(180.0, abs=1e-4)


def test_die_turned_by_a_cube_symmetry_is_90_off_but_0_modulo_the_cube():
    R_est = R_GT @ rot([0, 0, 1], 90)  # a quarter turn about the die's own z axis
    assert geodesic_deg(R_est, R_GT) == pytest.approx(90.0)
    assert rotation_error_modulo(R_est, R_GT, cube_rotations()) == pytest.approx(0.0, abs=1e-6)


def test_half_turn_about_x_is_180_true_and_0_modulo_the_cube():
    R_est = R_GT @ rot([1, 0, 0], 180)
    assert geodesic_deg(R_est, R_GT) == pytest.approx(180.0, abs=1e-6)
    assert rotation_error_modulo(R_est, R_GT, cube_rotations()) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("side", ["model", "camera"])
def test_a_10_degree_perturbation_is_10_both_ways(side):
    P = rot([0.2, -0.5, 0.4], 10.0)
    R_est = R_GT @ P if side == "model" else P @ R_GT
    assert geodesic_deg(R_est, R_GT) == pytest.approx(10.0)
    # The nearest other cube rotation is >= 90 - 10 degrees away: the identity wins.
    assert rotation_error_modulo(R_est, R_GT, cube_rotations()) == pytest.approx(10.0)


def test_modulo_an_identity_only_group_is_the_true_error():
    R_est = R_GT @ rot([0, 0, 1], 90)
    assert rotation_error_modulo(R_est, R_GT, np.eye(3)[None]) == pytest.approx(90.0)
    assert rotation_error_modulo(R_est, R_GT, np.zeros((0, 3, 3))) == pytest.approx(90.0)


# --------------------------------------------------------------------------- geometric group


def test_cube_rotations_are_the_24_proper_signed_permutations():
    G = cube_rotations()
    assert G.shape == (24, 3, 3) and np.allclose(G[0], np.eye(3))
    assert np.allclose(np.linalg.det(G), 1.0)
    assert len({tuple(np.round(g).astype(int).ravel()) for g in G}) == 24


def test_a_cube_surface_has_24_rotation_symmetries():
    pts = box_surface()
    G = geometric_symmetries(pts, diameter(pts))
    assert len(G) == 24 and np.allclose(G[0], np.eye(3))


def test_a_box_with_three_different_sides_has_4_and_finds_them_when_rotated():
    pts = box_surface((0.03, 0.02, 0.01))
    assert len(geometric_symmetries(pts, diameter(pts))) == 4  # identity and a half turn about each axis
    R0 = rot([1.0, 1.0, 0.2], 33.0)  # the box's axes are no longer the model axes: the principal frame finds them
    G = geometric_symmetries(pts @ R0.T, diameter(pts))
    assert len(G) == 4
    expected = [R0 @ np.diag(d) @ R0.T for d in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    for E in expected:
        assert min(geodesic_deg(G, E)) < 1.0


def test_an_asymmetric_shape_has_only_the_identity():
    pts = scalene_edges()
    G = geometric_symmetries(pts, diameter(pts))
    assert len(G) == 1 and np.allclose(G[0], np.eye(3))


@pytest.mark.slow
def test_the_built_in_die_is_geometrically_a_cube(registry):
    from synthgen.assets.measure import sample_model_points

    mesh = registry.mesh("die")
    pts = sample_model_points(mesh, 2000, 1)
    assert len(geometric_symmetries(pts, registry.get("die").diameter)) == 24


def test_class_group_joins_listed_and_geometric_symmetries_without_duplicates():
    half_turn_z = np.eye(4)
    half_turn_z[:3, :3] = rot([0, 0, 1], 180)
    assert len(class_rotation_group(half_turn_z[None], np.eye(3)[None])) == 2
    assert len(class_rotation_group(half_turn_z[None], cube_rotations())) == 24  # already in the cube group
    assert len(class_rotation_group(np.zeros((0, 4, 4)), np.zeros((0, 3, 3)))) == 1


# --------------------------------------------------------------------------- face toward the camera


def test_face_toward_camera_on_hand_cases():
    t = np.array([0.0, 0.0, 0.5])  # straight ahead: the camera looks at the model's -z face when R = I
    assert face_toward_camera(np.eye(3), t) == 5  # -z
    # A quarter turn about x takes model -y to camera -z, toward the camera.
    assert face_toward_camera(rot([1, 0, 0], 90), t) == 3  # -y
    assert face_toward_camera(rot([0, 1, 0], 180), t) == 4  # +z now faces the camera
    assert face_toward_camera(rot([0, 0, 1], 90), t) == 5  # turning about the view axis keeps the face
    # Far off to the right (+x), the camera sees the model's -x side.
    assert face_toward_camera(np.eye(3), np.array([0.3, 0.0, 1.0])) == 5
    assert face_toward_camera(np.eye(3), np.array([2.0, 0.0, 1.0])) == 1


def test_face_toward_camera_rejects_a_zero_translation():
    with pytest.raises(ValueError, match="t must not be zero"):
        face_toward_camera(np.eye(3), np.zeros(3))


# --------------------------------------------------------------------------- shares, confusion


def test_rotation_shares_within_15_30_45_on_a_hand_list():
    errors = [5.0, 15.0, 20.0, 40.0, 50.0, math.inf]
    assert M.rotation_shares(errors) == pytest.approx([200 / 6, 300 / 6, 400 / 6])  # 15 itself is within
    assert M.rotation_shares([10.0], [5.0, 10.0]) == pytest.approx([0.0, 100.0])


def test_class_order_puts_each_parent_before_its_child():
    names = ["giraffe_child", "zebra_parent", "die", "giraffe_parent", "zebra_child"]
    assert class_order(names) == ["die", "giraffe_parent", "giraffe_child", "zebra_parent", "zebra_child"]
    ids = {"die": 1, "zebra_parent": 2, "zebra_child": 3, "giraffe_parent": 4, "giraffe_child": 5}
    assert class_order(names, ids) == ["die", "zebra_parent", "zebra_child", "giraffe_parent", "giraffe_child"]
    assert parent_child_pairs(class_order(names)) == [
        ("giraffe_parent", "giraffe_child"),
        ("zebra_parent", "zebra_child"),
    ]


def test_confusion_matrix_counts_a_hand_case():
    classes = ["lion_parent", "lion_child", "die"]
    true = ["lion_parent", "lion_parent", "lion_parent", "lion_child", "lion_child", "die"]
    pred = ["lion_parent", "lion_child", None, "lion_parent", "lion_parent", "die"]
    counts, unpredicted = confusion_matrix(true, pred, classes)
    assert counts.tolist() == [[1, 1, 0], [2, 0, 0], [0, 0, 1]]
    assert unpredicted.tolist() == [1, 0, 0]
    with pytest.raises(ValueError, match="'tiger_parent' is not one of"):
        confusion_matrix(["die"], ["tiger_parent"], classes)


def test_confusion_summary_gives_parent_child_shares():
    recs = [
        {"class_name": t, "predicted_class": p}
        for t, p in [("lion_parent", "lion_parent"), ("lion_parent", "lion_child"), ("lion_parent", None),
                     ("lion_parent", "lion_parent"), ("lion_child", "lion_parent"), ("lion_child", "lion_child")]
    ]  # fmt: skip
    summary = confusion_summary(recs)
    assert summary["classes"] == ["lion_parent", "lion_child"]
    assert summary["counts"] == [[2, 1], [1, 1]] and summary["unpredicted"] == [1, 0]
    (pair,) = summary["parent_child"]
    assert (pair["n_parent"], pair["n_child"]) == (4, 2)
    assert pair["parent_as_child"] == pytest.approx(25.0) and pair["child_as_parent"] == pytest.approx(50.0)
    assert confusion_summary([{"class_name": "die", "predicted_class": "die"}]) is None
    assert confusion_summary([{"class_name": "die"}]) is None


def test_confusion_picture_is_written_with_a_column_for_unpredicted(tmp_path):
    summary = {"classes": ["a_parent", "a_child"], "counts": [[3, 1], [0, 4]], "unpredicted": [0, 0],
               "parent_child": [{"parent": "a_parent", "child": "a_child"}]}  # fmt: skip
    plain = Image.open(plot_confusion(summary, tmp_path / "c.png"))
    with_none = Image.open(plot_confusion({**summary, "unpredicted": [1, 0]}, tmp_path / "d.png"))
    assert plain.mode == "RGB" and with_none.size[0] > plain.size[0]
    assert with_none.size[1] == plain.size[1]


# --------------------------------------------------------------------------- records and report


def cube_class(obj_id=1, name="die"):
    pts = box_surface(n=10)
    return ObjectClass(obj_id, name, diameter(pts), False, pts.astype(np.float32),
                       np.zeros((8, 3), np.float32), np.zeros((0, 4, 4)))  # fmt: skip


def scalene_class(obj_id=2, name="shard"):
    pts = scalene_edges()
    return ObjectClass(obj_id, name, diameter(pts), False, pts.astype(np.float32),
                       np.zeros((8, 3), np.float32), np.zeros((0, 4, 4)))  # fmt: skip


K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def test_instance_records_carry_true_and_modulo_rotation_errors_and_the_face():
    objects = ObjectSet((cube_class(), scalene_class()))
    assert len(object_rotation_group(objects.classes[0])) == 24 and len(object_rotation_group(objects.classes[1])) == 1
    t = np.array([0.0, 0.0, 0.5])
    gt = [(np.eye(3), t)] * 4
    estimates = [(rot([0, 0, 1], 90), t), (rot([1, 0, 0], 90), t), None, (rot([0, 0, 1], 90), t)]
    recs = instance_records(objects, K, [1, 1, 1, 2], gt, estimates, predicted_classes=[0, 1, None, 1])
    yaw, tilt, miss, shard = recs
    assert yaw["rotation_error_deg"] == pytest.approx(90.0) and yaw["rotation_error_sym_deg"] == pytest.approx(0.0)
    assert yaw["rot_err_deg"] == yaw["rotation_error_deg"]
    assert yaw["face_correct"] is True  # a turn about the view axis shows the same face
    assert tilt["rotation_error_sym_deg"] == pytest.approx(0.0) and tilt["face_correct"] is False
    assert miss["rotation_error_deg"] is None and miss["rotation_error_sym_deg"] is None
    assert miss["face_correct"] is None and miss["add_m"] is None
    assert shard["rotation_error_sym_deg"] == pytest.approx(90.0) and "face_correct" not in shard
    assert [r["predicted_class"] for r in recs] == ["die", "shard", None, "shard"]
    assert [r["class_correct"] for r in recs] == [True, False, False, True]
    assert [r["obj_id"] for r in recs] == [1, 1, 1, 2]


def rotation_records():
    base = dict(symmetric=False, diameter=0.1, add_m=0.001, adds_m=None, proj2d_px=1.0)
    return [
        dict(base, class_name="die", obj_id=1, rotation_error_deg=90.0, rotation_error_sym_deg=2.0,
             face_correct=True, predicted_class="die", class_correct=True),
        dict(base, class_name="die", obj_id=1, rotation_error_deg=10.0, rotation_error_sym_deg=10.0,
             face_correct=False, predicted_class="die", class_correct=True),
        dict(base, class_name="die", obj_id=1, rotation_error_deg=40.0, rotation_error_sym_deg=40.0,
             face_correct=True, predicted_class="die", class_correct=True),
        dict(base, class_name="die", obj_id=1, add_m=None, proj2d_px=None, rotation_error_deg=None,
             rotation_error_sym_deg=None, face_correct=None, predicted_class="die", class_correct=True),
        dict(base, class_name="lion_child", obj_id=7, rotation_error_deg=20.0, rotation_error_sym_deg=20.0,
             predicted_class="lion_parent", class_correct=False),
        dict(base, class_name="lion_parent", obj_id=6, rotation_error_deg=50.0, rotation_error_sym_deg=50.0,
             predicted_class="lion_parent", class_correct=True),
    ]  # fmt: skip


def test_report_gives_rotation_medians_shares_and_face_accuracy_per_class_and_overall():
    report = M.build_report(rotation_records())
    assert [r["class_name"] for r in report["per_class"]] == ["die", "lion_parent", "lion_child"]
    die, lion_p, lion_c = report["per_class"]
    assert die["n_rot"] == 3 and die["n"] == 4  # the miss is not a rotation
    assert die["rot_median_deg"] == pytest.approx(40.0) and die["rot_sym_median_deg"] == pytest.approx(10.0)
    assert (die["rot_within_15"], die["rot_within_30"], die["rot_within_45"]) == pytest.approx((100 / 3, 100 / 3,
                                                                                                 200 / 3))  # fmt: skip
    assert (die["rot_sym_within_15"], die["rot_sym_within_30"], die["rot_sym_within_45"]) == pytest.approx(
        (200 / 3, 200 / 3, 100.0)
    )
    assert die["face_acc"] == pytest.approx(200 / 3)
    assert lion_c["rot_median_deg"] == pytest.approx(20.0) and lion_c["face_acc"] is None
    assert lion_p["rot_within_45"] == 0.0 and lion_p["rot_sym_within_45"] == 0.0
    pooled = report["overall"]["pooled"]
    assert pooled["n_rot"] == 5 and pooled["rot_median_deg"] == pytest.approx(40.0)  # [10, 20, 40, 50, 90]
    assert pooled["rot_within_30"] == pytest.approx(40.0) and pooled["face_acc"] == pytest.approx(200 / 3)
    mean = report["overall"]["class_mean"]
    assert mean["n_rot"] == 5
    assert mean["rot_median_deg"] == pytest.approx((40.0 + 50.0 + 20.0) / 3)
    assert mean["face_acc"] == pytest.approx(200 / 3)  # the only class where it is defined
    assert report["thresholds"]["rotation_deg"] == [15.0, 30.0, 45.0]


def test_report_summarises_parent_child_confusion_and_formats_it():
    report = M.build_report(rotation_records())
    conf = report["confusion"]
    assert conf["classes"] == ["die", "lion_parent", "lion_child"]
    assert conf["counts"] == [[4, 0, 0], [0, 1, 0], [0, 1, 0]]
    (pair,) = conf["parent_child"]
    assert (pair["parent_as_child"], pair["child_as_parent"]) == (0.0, 100.0)
    text = M.format_report(report)
    assert "lion_child -> lion_parent: 100.00 (n 1)" in text
    rotation = text.split("Rotation, detected instances")[1]
    die_line = next(line for line in rotation.splitlines() if line.startswith("die"))
    assert die_line.split()[1:4] == ["3", "40.00", "10.00"] and die_line.split()[-1] == "66.67"


def test_method_tables_keep_the_methods_columns_and_order():
    report = M.build_report(rotation_records())
    text = M.format_method_tables(report, "Animal toys")
    t39, t310 = text.split("\n\n")
    assert t39.splitlines()[1].split() == ["Dataset", "ADD(-S)", "ADD", "AUC", "2D-Proj", "Accuracy"]
    assert t39.splitlines()[2].startswith("Animal toys")
    rows = [line.split()[0] for line in t310.splitlines()[2:]]
    assert rows == ["die", "lion_parent", "lion_child", "MEAN"]
    mean = report["overall"]["class_mean"]
    assert t310.splitlines()[-1].split()[1:] == [f"{mean['add_s_10pct']:.2f}", f"{mean['add_s_auc']:.2f}",
                                                  f"{mean['proj2d_5px']:.2f}"]  # fmt: skip


def test_rotation_columns_round_trip_through_the_csv(tmp_path):
    import csv

    report = M.build_report(rotation_records())
    M.write_report(report, tmp_path / "r.json", tmp_path / "r.csv")
    rows = list(csv.DictReader((tmp_path / "r.csv").open()))
    assert [r["class_name"] for r in rows] == ["die", "lion_parent", "lion_child", "MEAN", "ALL"]
    assert float(rows[0]["rot_sym_median_deg"]) == pytest.approx(10.0) and rows[2]["face_acc"] == ""
