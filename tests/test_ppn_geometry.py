"""PPN targets, decoding, losses, NMS, transforms and evaluation matching, on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from batch_factory import instance_batch

from synthgen.assets.measure import sample_model_points
from synthgen.assets.mesh import AssetMesh
from synthgen.core import geometry as np_geometry
from synthgen.core.geometry import random_rotations
from train.data.batch import Batch
from train.data.decoded import ArraySample
from train.data.objects import symmetry_transforms
from train.data.pose_stats import pose_statistics
from train.data.transforms import OnlineAugment, crop_and_resize, object_centres_px, resize_to_input
from train.evaluation.evaluate import MeanPoseBaseline
from train.evaluation.matching import match_detections
from train.method import Detection
from train.ppn.decode import box_iou, decode_poses, detect, projected_boxes, quaternion_to_rotation_matrix
from train.ppn.losses import PPNLossWeights, model_point_distance, ppn_loss
from train.ppn.targets import build_ppn_targets

SIZE, GRID = 320, 10
K_IN = torch.tensor([[300.0, 0.0, 159.5], [0.0, 310.0, 161.0], [0.0, 0.0, 1.0]])
CUBE = np.array([[x, y, z] for x in (-0.008, 0.008) for y in (-0.008, 0.008) for z in (-0.008, 0.008)])


def batch_of(poses: list[list[tuple[int, np.ndarray, np.ndarray]]], max_objects: int = 4) -> Batch:
    B = len(poses)
    obj_ids = torch.zeros(B, max_objects, dtype=torch.long)
    R_all = torch.eye(3).expand(B, max_objects, 3, 3).clone()
    t_all = torch.zeros(B, max_objects, 3)
    valid = torch.zeros(B, max_objects, dtype=torch.bool)
    for b, instances in enumerate(poses):
        for m, (obj_id, R, t) in enumerate(instances):
            obj_ids[b, m] = obj_id
            R_all[b, m] = torch.as_tensor(R, dtype=torch.float32)
            t_all[b, m] = torch.as_tensor(t, dtype=torch.float32)
            valid[b, m] = True
    return instance_batch(K_IN.expand(B, 3, 3).clone(), obj_ids, R_all, t_all, valid)


def outputs_from_targets(targets, depth_ref: float) -> dict[str, torch.Tensor]:
    """Raw PPN outputs that decode exactly to the targets at object cells (the inverse of decode)."""
    B, C, S, _ = targets.conf.shape
    quat = torch.zeros(B, C, 4, S, S)
    quat[:, :, 0] = 1.0
    for b, k, y, x in targets.object_cells.nonzero().tolist():
        q = np_geometry.rotation_matrix_to_quaternion(targets.R[b, k, y, x].double().numpy())
        quat[b, k, :, y, x] = torch.as_tensor(q, dtype=torch.float32)
    off = targets.offset.clamp(1e-4, 1 - 1e-4)
    return {
        "quat": quat,
        "offset": torch.log(off / (1 - off)).permute(0, 1, 4, 2, 3),
        "depth": torch.log(targets.t[..., 2].clamp_min(1e-6) / depth_ref),
        "conf": torch.where(targets.object_cells, 10.0, -10.0),
    }


def test_decoding_the_targets_recovers_every_ground_truth_pose():
    rng = np.random.default_rng(0)
    poses = [[(1, random_rotations(rng), rng.uniform([-0.05, -0.05, 0.2], [0.05, 0.05, 0.5])) for _ in range(3)]
             for _ in range(2)]  # fmt: skip
    batch = batch_of(poses)
    targets = build_ppn_targets(batch, torch.tensor([-1, 0]), 1, SIZE, GRID)
    decoded = decode_poses(outputs_from_targets(targets, 0.3), batch.K, SIZE, 0.3)
    cells = targets.object_cells
    assert int(cells.sum()) + targets.dropped == 6
    torch.testing.assert_close(decoded.t[cells], targets.t[cells], atol=2e-5, rtol=0)
    torch.testing.assert_close(decoded.R[cells], targets.R[cells], atol=1e-5, rtol=0)
    # the decoded centre is the projection of t, and the cell is the one it falls in
    uvw = (K_IN @ targets.t[cells].T).T
    torch.testing.assert_close(decoded.centre[cells], uvw[:, :2] / uvw[:, 2:], atol=1e-3, rtol=0)


def test_the_target_cell_is_the_one_holding_the_projected_centre():
    t = np.array([0.02, -0.01, 0.3])
    targets = build_ppn_targets(batch_of([[(1, np.eye(3), t)]]), torch.tensor([-1, 0]), 1, SIZE, GRID)
    u = 300.0 * 0.02 / 0.3 + 159.5
    v = 310.0 * -0.01 / 0.3 + 161.0
    gx, gy = math.floor((u + 0.5) / 32), math.floor((v + 0.5) / 32)
    assert targets.object_cells[0, 0].nonzero().tolist() == [[gy, gx]]
    assert targets.offset[0, 0, gy, gx].tolist() == pytest.approx([(u + 0.5) / 32 - gx, (v + 0.5) / 32 - gy], abs=1e-5)


def test_two_instances_in_one_cell_keep_the_nearer_one():
    near, far = np.array([0.0, 0.0, 0.25]), np.array([0.0005, 0.0, 0.5])
    targets = build_ppn_targets(batch_of([[(1, np.eye(3), far), (1, np.eye(3), near)]]), torch.tensor([-1, 0]), 1,
                                SIZE, GRID)  # fmt: skip
    assert targets.dropped == 1
    assert float(targets.t[targets.object_cells][0, 2]) == pytest.approx(0.25)


def test_an_instance_of_an_unknown_class_is_an_error_naming_its_id():
    with pytest.raises(ValueError, match="obj_id 7"):
        build_ppn_targets(batch_of([[(7, np.eye(3), np.array([0, 0, 0.3]))]]), torch.tensor([-1, 0]), 1, SIZE, GRID)


def test_quaternion_to_matrix_matches_synthgen_geometry():
    rng = np.random.default_rng(1)
    R = random_rotations(rng, 20)
    q = np.stack([np_geometry.rotation_matrix_to_quaternion(r) for r in R])
    got = quaternion_to_rotation_matrix(torch.as_tensor(q * 3.0))  # any norm
    np.testing.assert_allclose(got.numpy(), R, atol=1e-6)


def test_model_point_distance_of_an_x_shift_is_the_shift():
    pts = cube_points(500, scale=2)
    R = torch.eye(3)[None]
    d = model_point_distance(R, torch.tensor([[0.013, 0, 0.3]]), R, torch.tensor([[0.0, 0, 0.3]]), pts[None],
                             torch.tensor([False]))  # fmt: skip
    assert float(d) == pytest.approx(0.013, abs=1e-6)


def test_symmetric_distance_of_a_quarter_turn_of_a_cube_is_near_zero_and_plain_distance_is_not():
    pts = cube_points(2000)
    Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])[None]
    t = torch.tensor([[0.0, 0, 0.3]])
    args = (Rz, t, torch.eye(3)[None], t, pts[None])
    plain = float(model_point_distance(*args, torch.tensor([False])))
    sym = float(model_point_distance(*args, torch.tensor([True])))
    assert plain > 0.005
    assert sym < 0.0008


def cube_points(count: int, scale: float = 1.0) -> torch.Tensor:
    """(count, 3) float32 surface points of the 16 mm cube (times `scale`), the project's model-point sampler."""
    return torch.as_tensor(
        sample_model_points(AssetMesh(CUBE * scale, _cube_faces()), count, seed=0), dtype=torch.float32
    )


def _cube_faces() -> np.ndarray:
    # corners indexed by bits (x: 4, y: 2, z: 1); two triangles per face
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return np.array([tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])


def test_the_loss_of_a_perfect_prediction_is_zero_pose_and_near_zero_confidence():
    rng = np.random.default_rng(2)
    batch = batch_of([[(1, random_rotations(rng), np.array([0.01, 0.02, 0.3]))]])
    targets = build_ppn_targets(batch, torch.tensor([-1, 0]), 1, SIZE, GRID)
    poses = decode_poses(outputs_from_targets(targets, 0.3), batch.K, SIZE, 0.3)
    pts = torch.as_tensor(CUBE, dtype=torch.float32)[None]
    losses = ppn_loss(poses, targets, pts, torch.tensor([False]))
    assert float(losses["pose"]) < 0.05  # mm
    assert float(losses["conf"]) < 1e-3


def test_early_confidence_weights_object_cells_5_and_empty_cells_half_then_1_late():
    batch = batch_of([[(1, np.eye(3), np.array([0.0, 0.0, 0.3]))]])
    targets = build_ppn_targets(batch, torch.tensor([-1, 0]), 1, SIZE, GRID)
    raw = outputs_from_targets(targets, 0.3)
    raw["conf"] = torch.zeros_like(raw["conf"])  # sigmoid 0.5 everywhere: error 0.25 per cell
    poses = decode_poses(raw, batch.K, SIZE, 0.3)
    pts = torch.as_tensor(CUBE, dtype=torch.float32)[None]
    early = ppn_loss(poses, targets, pts, torch.tensor([False]), PPNLossWeights(), late=False)
    late = ppn_loss(poses, targets, pts, torch.tensor([False]), PPNLossWeights(), late=True)
    assert float(early["conf"]) == pytest.approx(0.25 * (5.0 + 0.5 * 99))
    assert float(late["conf"]) == pytest.approx(0.25 * 100)
    assert float(early["total"]) == pytest.approx(0.1 * float(early["pose"]) + 0.05 * float(early["conf"]))


def test_nms_keeps_one_of_two_overlapping_proposals_and_both_of_two_apart():
    B, C, S = 1, 1, GRID
    conf = torch.zeros(B, C, S, S)
    R = torch.eye(3).expand(B, C, S, S, 3, 3).clone()
    t = torch.zeros(B, C, S, S, 3)
    t[..., 2] = 0.3
    conf[0, 0, 2, 2], t[0, 0, 2, 2] = 0.9, torch.tensor([0.0, 0.0, 0.3])
    conf[0, 0, 2, 3], t[0, 0, 2, 3] = 0.8, torch.tensor([0.002, 0.0, 0.3])  # same object, neighbour cell
    conf[0, 0, 8, 8], t[0, 0, 8, 8] = 0.7, torch.tensor([0.1, 0.1, 0.3])  # another object
    from train.ppn.decode import PPNPoses

    poses = PPNPoses(conf=conf, R=R, t=t, centre=torch.zeros(B, C, S, S, 2))
    corners = torch.as_tensor(CUBE, dtype=torch.float32)[None]
    dets = detect(poses, K_IN[None], corners, conf_threshold=0.5)[0]
    assert [d.cell for d in dets] == [(2, 2), (8, 8)]
    assert [d.confidence for d in dets] == pytest.approx([0.9, 0.7])


def test_box_iou_of_hand_boxes():
    a = torch.tensor([[0.0, 0, 10, 10]])
    b = torch.tensor([[5.0, 0, 15, 10], [20.0, 20, 30, 30], [0.0, 0, 10, 10]])
    assert box_iou(a, b)[0].tolist() == pytest.approx([50 / 150, 0.0, 1.0])


def test_projected_boxes_bound_the_projected_corners():
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.3]])
    box = projected_boxes(R, t, torch.as_tensor(CUBE, dtype=torch.float32), K_IN)[0]
    # nearest face at z = 0.292: half-width 0.008 * 300 / 0.292 px
    assert float(box[2] - box[0]) == pytest.approx(2 * 0.008 * 300 / 0.292, rel=1e-4)


def test_matching_is_greedy_by_centre_distance_and_each_detection_is_used_once():
    K = K_IN.double().numpy()
    gt_t = [np.array([0.0, 0.0, 0.3]), np.array([0.05, 0.0, 0.3])]

    def det(x: float, k: int = 0) -> Detection:
        return Detection(k, 0.9, torch.eye(3), torch.tensor([x, 0.0, 0.3]), (0, 0))

    assert match_detections([0, 0], gt_t, [det(0.049), det(0.001)], K) == [1, 0]
    assert match_detections([0, 0], gt_t, [det(0.001)], K) == [0, None]
    assert match_detections([0], gt_t[:1], [det(0.0, k=1)], K) == [None]  # another class never matches


def test_mean_pose_baseline_predicts_the_mean_translation_and_the_nearest_mean_rotation():
    Rz = lambda a: np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    stats = pose_statistics([(1, Rz(0.2), np.array([0.0, 0, 0.2])), (1, Rz(-0.2), np.array([0.02, 0, 0.8]))])
    R, t = MeanPoseBaseline(stats).estimate(1)
    np.testing.assert_allclose(t, [0.01, 0, 0.5])
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert stats.depth_ref == pytest.approx(0.4)  # geometric mean of 0.2 and 0.8
    assert MeanPoseBaseline(stats).estimate(2) is None


def test_continuous_symmetry_is_discretised_about_its_axis():
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, steps=4)
    assert syms.shape == (3, 4, 4)
    np.testing.assert_allclose(syms[0][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


# ------------------------------------------------------------------------------------------ transforms


def dot_image(K: np.ndarray, t: np.ndarray, size=(480, 640)) -> ArraySample:
    """A grey image with a 3x3 white square at the projection of t (its centre pixel exact)."""
    img = np.full((*size, 3), 60, np.uint8)
    u, v = object_centres_px(K, [(np.eye(3), t)])[0]
    ui, vi = round(u), round(v)
    img[vi - 1 : vi + 2, ui - 1 : ui + 2] = 255
    return ArraySample("k", img, K, obj_ids=[1], poses=[(np.eye(3), t)])


def brightest(img: np.ndarray) -> tuple[float, float]:
    g = img[..., 0].astype(np.float64) - 60
    g[g < 0] = 0
    ys, xs = np.mgrid[: g.shape[0], : g.shape[1]]
    return float((g * xs).sum() / g.sum()), float((g * ys).sum() / g.sum())


@pytest.mark.parametrize("window", [(0, 0, 640, 480), (100.0, 50.0, 400.0, 300.0), (37.5, 12.25, 520.0, 440.0),
                                    (280, 200, 100, 80)])  # fmt: skip
def test_the_updated_K_projects_the_object_centre_onto_its_pixels(window):
    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    t = np.array([0.0, 0.0, 0.5])  # projects onto pixel (320, 240), inside every window
    out = crop_and_resize(dot_image(K, t), window, (320, 320))
    u, v = object_centres_px(out.K, [(np.eye(3), t)])[0]
    bu, bv = brightest(out.image)
    assert (bu, bv) == pytest.approx((u, v), abs=0.35)
    np.testing.assert_array_equal(out.K_source, K)


def test_resize_to_input_scales_K_per_axis():
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    out = resize_to_input(dot_image(K, np.array([0.03, -0.02, 0.4])), 416)
    assert out.image.shape == (416, 416, 3)
    assert out.K[0, 0] == pytest.approx(600 * 416 / 640)
    assert out.K[1, 1] == pytest.approx(600 * 416 / 480)
    assert out.K[0, 2] == pytest.approx(320 * 416 / 640 - 0.5)


def test_online_augmentation_keeps_every_object_centre_in_view_and_is_reproducible():
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    t = np.array([0.2, 0.15, 0.5])  # near the bottom-right corner
    sample = dot_image(K, t)
    augment = OnlineAugment(320, zoom=(0.5, 0.8), shift=0.3)
    for seed in range(20):
        out = augment(sample, np.random.default_rng(seed))
        u, v = object_centres_px(out.K, [(np.eye(3), t)])[0]
        assert -0.5 <= u < 319.5 and -0.5 <= v < 319.5
    a = augment(sample, np.random.default_rng(3))
    b = augment(sample, np.random.default_rng(3))
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.K, b.K)


def test_the_same_appearance_under_twice_the_focal_length_decodes_twice_as_far():
    outputs = {"quat": torch.zeros(1, 1, 4, GRID, GRID), "offset": torch.zeros(1, 1, 2, GRID, GRID),
               "depth": torch.full((1, 1, GRID, GRID), 0.2), "conf": torch.zeros(1, 1, GRID, GRID)}  # fmt: skip
    outputs["quat"][:, :, 0] = 1
    K2 = K_IN.clone()
    K2[:2, :2] *= 2
    f = float((K_IN[0, 0] * K_IN[1, 1]).sqrt())
    near = decode_poses(outputs, K_IN[None], SIZE, 0.3, focal_ref=f).t[..., 2]
    far = decode_poses(outputs, K2[None], SIZE, 0.3, focal_ref=f).t[..., 2]
    torch.testing.assert_close(near, torch.full_like(near, 0.3 * math.exp(0.2)))
    torch.testing.assert_close(far, 2 * near)


def _loss_of(R_pred, t_pred, R_gt, t_gt, mode: str, pts: torch.Tensor) -> torch.Tensor:
    from train.ppn.decode import PPNPoses
    from train.ppn.targets import PPNTargets

    shape = (1, 1, 1, 1)
    conf = torch.ones(shape)
    poses = PPNPoses(conf=conf, R=R_pred.view(*shape, 3, 3), t=t_pred.view(*shape, 3), centre=torch.zeros(*shape, 2))
    targets = PPNTargets(conf=conf, R=R_gt.view(*shape, 3, 3), t=t_gt.view(*shape, 3),
                         offset=torch.zeros(*shape, 2), dropped=0)  # fmt: skip
    return ppn_loss(poses, targets, pts[None], torch.tensor([False]), mode=mode)["pose"]


def test_disentangled_pose_loss_is_the_translation_error_plus_the_rotation_only_distance():
    pts = cube_points(1000)
    t = torch.tensor([0.0, 0.0, 0.3])
    Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    shift = torch.tensor([0.03, 0.0, 0.0])
    assert float(_loss_of(torch.eye(3), t + shift, torch.eye(3), t, "disentangled", pts)) == pytest.approx(
        30.0, rel=1e-4
    )
    rot_only = float(_loss_of(Rz, t, torch.eye(3), t, "coupled", pts))
    assert float(_loss_of(Rz, t, torch.eye(3), t, "disentangled", pts)) == pytest.approx(rot_only, rel=1e-5)
    both = float(_loss_of(Rz, t + shift, torch.eye(3), t, "disentangled", pts))
    assert both == pytest.approx(30.0 + rot_only, rel=1e-4)


def test_with_a_large_translation_error_only_the_disentangled_loss_keeps_a_rotation_gradient():
    pts = cube_points(2000)
    t = torch.tensor([0.0, 0.0, 0.3])
    grads = {}
    for mode in ("coupled", "disentangled"):
        q = torch.tensor([0.97, 0.2, 0.1, 0.05], requires_grad=True)  # about 28 degrees off
        _loss_of(
            quaternion_to_rotation_matrix(q), t + torch.tensor([0.05, 0.0, 0.03]), torch.eye(3), t, mode, pts
        ).backward()
        grads[mode] = float(q.grad.norm())
    assert grads["disentangled"] > 5 * grads["coupled"], grads
