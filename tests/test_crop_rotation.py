"""The crop rotation head: ray rotations, allocentric rotations, crops, anchors, targets, decoding, learning."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from synthgen.core.geometry import random_rotations
from train.geometry.symmetry import geodesic_deg
from train.ppn.crop_rotation import (
    CROP_MARGIN,
    CropRotationHead,
    allocentric_to_egocentric,
    crop_around,
    crop_instances,
    egocentric_to_allocentric,
    ray_rotation,
    rotation_anchors,
)
from train.ppn.crop_spec import CropSpec

K = torch.tensor([[500.0, 0.0, 160.0], [0.0, 350.0, 120.0], [0.0, 0.0, 1.0]])  # f_x != f_y: a resized input


def rotations(n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.tensor(np.stack([random_rotations(rng) for _ in range(n)]), dtype=torch.float32)


def test_the_ray_rotation_takes_the_optical_axis_onto_the_ray_and_is_the_identity_at_the_principal_point():
    uv = torch.tensor([[160.0, 120.0], [0.0, 0.0], [319.0, 17.0], [40.0, 239.0]])
    R = ray_rotation(K.expand(4, 3, 3), uv)
    rays = torch.linalg.solve(K.expand(4, 3, 3), torch.cat([uv, torch.ones(4, 1)], 1).unsqueeze(-1)).squeeze(-1)
    rays = rays / rays.norm(dim=1, keepdim=True)
    torch.testing.assert_close(R[:, :, 2], rays, atol=1e-6, rtol=0)
    torch.testing.assert_close(R[0], torch.eye(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(4, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(4), atol=1e-5, rtol=0)
    # the smallest such rotation: its axis is perpendicular to the optical axis (no roll about it)
    assert float(geodesic_deg(R[1].double().numpy(), np.eye(3))) == pytest.approx(
        float(np.degrees(np.arccos(rays[1, 2]))), abs=1e-3
    )


def test_allocentric_and_egocentric_rotations_round_trip():
    R = rotations(5)
    R_ray = ray_rotation(K.expand(5, 3, 3), torch.rand(5, 2) * 300)
    torch.testing.assert_close(allocentric_to_egocentric(egocentric_to_allocentric(R, R_ray), R_ray), R, atol=1e-5,
                               rtol=0)  # fmt: skip


def test_an_object_seen_off_axis_under_the_same_allocentric_rotation_looks_the_same():
    """Two instances with one allocentric rotation at different rays: the same object-to-ray geometry."""
    R_allo = rotations(1)[0]
    uv = torch.tensor([[160.0, 120.0], [300.0, 30.0]])
    R_ray = ray_rotation(K.expand(2, 3, 3), uv)
    R_ego = allocentric_to_egocentric(R_allo.expand(2, 3, 3), R_ray)
    # the direction from the object to the camera, in model coordinates, is the same for both
    view_dirs = [-(R_ego[i].T @ R_ray[i][:, 2]) for i in range(2)]
    torch.testing.assert_close(view_dirs[0], view_dirs[1], atol=1e-5, rtol=0)


def test_a_crop_is_centred_on_the_projection_and_spans_the_margin_times_the_diameter_on_both_axes():
    """A disc of a sphere's projected size, drawn under f_x != f_y, fills 1 / CROP_MARGIN of the crop on both axes."""
    H, W, size, diameter = 240, 320, 64, 0.04
    t = torch.tensor([[0.03, -0.02, 0.5]])
    u = float(K[0, 0] * t[0, 0] / t[0, 2] + K[0, 2])
    v = float(K[1, 1] * t[0, 1] / t[0, 2] + K[1, 2])
    rx, ry = float(K[0, 0]) * diameter / 2 / 0.5, float(K[1, 1]) * diameter / 2 / 0.5
    yy, xx = np.mgrid[0:H, 0:W]
    disc = ((xx - u) / rx) ** 2 + ((yy - v) / ry) ** 2 <= 1.0
    image = torch.zeros(1, 3, H, W)
    image[0, :, torch.from_numpy(disc)] = 1.0
    crops, R_ray = crop_instances(image, torch.tensor([0]), K[None], t, diameter, size)
    mask = crops[0, 0].numpy() > 0.5
    rows, cols = np.nonzero(mask)
    expected = size / CROP_MARGIN
    assert cols.max() - cols.min() + 1 == pytest.approx(expected, abs=2.0)
    assert rows.max() - rows.min() + 1 == pytest.approx(expected, abs=2.0)
    assert (cols.min() + cols.max()) / 2 == pytest.approx((size - 1) / 2, abs=1.0)
    assert (rows.min() + rows.max()) / 2 == pytest.approx((size - 1) / 2, abs=1.0)
    torch.testing.assert_close(R_ray, ray_rotation(K[None], torch.tensor([[u, v]])), atol=1e-5, rtol=0)


def test_jittered_crops_stay_within_the_jitter_and_uint8_images_are_scaled():
    images = torch.full((1, 3, 240, 320), 255, dtype=torch.uint8)
    t = torch.tensor([[0.0, 0.0, 0.4]]).expand(50, 3)
    gen = torch.Generator().manual_seed(0)
    crops, R_ray = crop_instances(images, torch.zeros(50, dtype=torch.long), K.expand(50, 3, 3), t, 0.03, 32,
                                  jitter=0.1, generator=gen)  # fmt: skip
    assert crops.shape == (50, 3, 32, 32) and float(crops.max()) == pytest.approx(1.0)
    angles = geodesic_deg(R_ray.double().numpy(), np.eye(3))
    # the centre moves by at most 10% of a side of 1.25 * f * 0.03 / 0.4 px
    limit = np.degrees(np.arctan(0.1 * CROP_MARGIN * 0.03 / 0.4 * np.sqrt(2)))
    assert 0 < angles.max() <= limit + 1e-3


def test_a_crop_read_from_its_window_equals_grid_sampling_the_whole_image():
    """crop_around reads each crop's window only; the crops are those of one grid_sample over the whole
    image (zeros outside), also for crops over the border or wholly outside and for uint8 images."""
    gen = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (3, 3, 240, 320), dtype=torch.uint8, generator=gen)
    n = 40
    index = torch.randint(0, 3, (n,), generator=gen)
    Ks = K.expand(n, 3, 3)
    uv = torch.rand(n, 2, generator=gen) * torch.tensor([420.0, 340.0]) - 50  # some over the border or outside
    side = (torch.rand(n, generator=gen) * 150 + 5) / 400  # normalised camera units
    uv[0] = torch.tensor([-200.0, -200.0])  # wholly outside: black
    crops, R_ray = crop_around(images, index, Ks, uv, side, 24)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = side * Ks[:, 0, 0] / 320
    theta[:, 1, 1] = side * Ks[:, 1, 1] / 240
    theta[:, 0, 2] = (2 * uv[:, 0] + 1) / 320 - 1
    theta[:, 1, 2] = (2 * uv[:, 1] + 1) / 240 - 1
    grid = F.affine_grid(theta, [n, 3, 24, 24], align_corners=False)
    expected = F.grid_sample(images[index].float() / 255, grid, mode="bilinear", align_corners=False)
    torch.testing.assert_close(crops, expected, atol=2e-4, rtol=0)
    assert float(crops[0].abs().max()) == 0.0 and float(crops.max()) > 0.9
    torch.testing.assert_close(R_ray, ray_rotation(Ks, uv), atol=1e-6, rtol=0)


def test_a_rolled_crop_shows_the_rolled_allocentric_pose_and_its_residual_along_its_own_axes():
    """Three marked points of an object (its centre and two others), drawn where K projects them; a crop
    turned by 0.7 rad, off the centre by a few pixels, must show each mark where the rolled camera
    (CropSpec.allocentric: Rz(roll)^T R_ray^T R, the object on its axis) projects it, and its residual
    targets must point at the centre mark along the crop's own axes. Wrong signs move the marks ~14 px."""
    K_ = torch.tensor([[500.0, 0.0, 160.0], [0.0, 470.0, 120.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    R = torch.from_numpy(random_rotations(np.random.default_rng(5)))
    t = torch.tensor([0.02, -0.01, 0.6], dtype=torch.float64)
    points = torch.tensor([[0.0, 0.0, 0.0], [0.025, 0.0, 0.004], [0.0, -0.012, 0.02]], dtype=torch.float64)
    cam = points @ R.T + t
    uv = (cam @ K_.T)[:, :2] / cam[:, 2:3]
    yy, xx = np.mgrid[0:240, 0:320]
    image = torch.zeros(1, 3, 240, 320)
    for c in range(3):  # mark c in channel c
        image[0, c] = torch.from_numpy(((xx - float(uv[c, 0])) ** 2 + (yy - float(uv[c, 1])) ** 2 <= 9.0) * 1.0)
    f = float((K_[0, 0] * K_[1, 1]).sqrt())
    size = torch.tensor([f * 0.06 / 0.6])
    for roll in (0.0, 0.7):
        spec = CropSpec(torch.tensor([0]), K_[None].float(), (uv[:1] + torch.tensor([3.0, -2.0])).float(), size.float(),
                        torch.tensor([roll]))  # fmt: skip
        crops, _ = spec.cut(image, 64)
        # where the rolled camera on the crop centre's ray, the object at distance |t| on its axis, puts each mark
        R_allo = spec.allocentric(R[None].float()).double()[0]
        seen = points @ R_allo.T + torch.tensor([0.0, 0.0, float(t.norm())], dtype=torch.float64)
        off = spec.residual_targets(uv[:1].float(), size.float())[0, :2].double()  # the centre's, in crop sides
        seen_centre = off * 64 + 31.5
        half_side = CROP_MARGIN * float(size) / f / 2
        expected = seen[:, :2] / seen[:, 2:3] / half_side * 32 + 31.5 + (seen_centre - 31.5)
        rows, cols = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
        for c in range(3):
            w = crops[0, c].double()
            found = torch.stack([(w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()])
            assert torch.allclose(found, expected[c], atol=0.75), (roll, c, found, expected[c])
        back_uv, back_size = spec.apply_residual(spec.residual_targets(uv[:1].float(), size.float()))
        torch.testing.assert_close(back_uv, uv[:1].float(), atol=1e-3, rtol=0)
        torch.testing.assert_close(back_size, size.float())


def rotz(deg: float) -> torch.Tensor:
    a = np.radians(deg)
    return torch.tensor(
        [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32
    )


def test_the_anchors_are_rotations_that_cover_so3_within_14_degrees():
    A = rotation_anchors(4096)
    torch.testing.assert_close(A @ A.transpose(1, 2), torch.eye(3).expand(4096, 3, 3), atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(A), torch.ones(4096), atol=1e-5)
    torch.testing.assert_close(rotation_anchors(4096), A)  # deterministic: a checkpoint's logits keep their meaning
    R = rotations(1000, seed=1)
    cos = ((torch.einsum("bij,nij->bn", R, A) - 1) / 2).clamp(-1, 1)
    nearest = torch.rad2deg(torch.acos(cos.max(dim=1).values))
    assert float(nearest.max()) < 14.0 and float(nearest.median()) < 9.0


def test_the_soft_target_peaks_at_the_true_rotation_and_splits_over_listed_symmetries():
    head = CropRotationHead([np.eye(3)[None], np.stack([np.eye(3), rotz(180).double().numpy()])], size=16)
    R = rotations(3, seed=2)
    for k in (0, 1):
        target = head.targets(R, torch.full((3,), k))
        torch.testing.assert_close(target.sum(dim=1), torch.ones(3))
        best = head.anchors[target.argmax(dim=1)].double().numpy()
        err = geodesic_deg(best, R.double().numpy())
        if k == 1:  # either of the two equivalent poses
            err = np.minimum(err, geodesic_deg(best, (R @ rotz(180)).double().numpy()))
        assert float(np.max(err)) < 14.0
    # class 1 lists a half turn about z: R and R Rz(180) carry equal mass
    target = head.targets(R[:1], torch.tensor([1]))[0]
    near = [
        geodesic_deg(head.anchors.double().numpy(), (R[0] @ S).double().numpy()) < 45 for S in (torch.eye(3), rotz(180))
    ]
    assert float(target[torch.from_numpy(near[0])].sum()) == pytest.approx(
        float(target[torch.from_numpy(near[1])].sum()), rel=0.05
    )
    assert float(target[torch.from_numpy(near[0] | near[1])].sum()) > 0.95


def test_decoding_refines_between_anchors_and_turns_the_rotation_into_the_camera_frame():
    head = CropRotationHead([np.eye(3)[None]], size=16)
    R = rotations(20, seed=4)
    logits = head.targets(R, torch.zeros(20, dtype=torch.long)).clamp_min(1e-30).log()
    decoded = head.decode(logits)
    err = geodesic_deg(decoded.double().numpy(), R.double().numpy())
    best = head.anchors[logits.argmax(dim=1)]
    err_best = geodesic_deg(best.double().numpy(), R.double().numpy())
    assert err.max() < 3.0 and err.mean() < err_best.mean()
    R_ray = ray_rotation(K.expand(20, 3, 3), torch.rand(20, 2, generator=torch.Generator().manual_seed(0)) * 300)
    head.forward = lambda crops, classes: logits  # the decoding alone, for these logits
    torch.testing.assert_close(head.rotation(torch.zeros(20, 3, 16, 16), torch.zeros(20, dtype=torch.long), R_ray),
                               R_ray @ decoded, atol=1e-5, rtol=0)  # fmt: skip


def turned_l_crops() -> tuple[torch.Tensor, torch.Tensor]:
    """(4, 3, 16, 16) an L-shaped mark turned by 0, 90, 180 and 270 degrees about the view axis, and the
    allocentric rotations they show (clockwise on screen = +z, y down)."""
    base = torch.zeros(3, 16, 16)
    base[:, 2:14, 3:6] = 1.0  # the L's stem
    base[:, 11:14, 3:12] = 1.0  # its foot
    crops = torch.stack([torch.rot90(base, k=-k, dims=(1, 2)) for k in range(4)])
    return crops, torch.stack([rotz(a) for a in (0, 90, 180, 270)])


def train_head(head: CropRotationHead, crops: torch.Tensor, R_allo: torch.Tensor, shown: torch.Tensor) -> None:
    """60 real Adam steps of 16 noisy crops drawn from `shown`'s (turn, class) rows, then eval mode."""
    optimiser = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(60):
        turn, classes = shown[torch.randint(len(shown), (16,))].T
        loss = head.loss(crops[turn] + 0.05 * torch.randn(16, 3, 16, 16), classes, R_allo[turn])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    head.eval()


def test_the_head_learns_the_in_plane_turn_of_an_asymmetric_pattern_in_a_few_steps():
    torch.manual_seed(0)
    crops, R_allo = turned_l_crops()
    head = CropRotationHead([np.eye(3)[None]], size=16, width=4, anchors=512)
    train_head(head, crops, R_allo, torch.tensor([[k, 0] for k in range(4)]))
    with torch.no_grad():
        decoded = head.decode(head(crops, torch.zeros(4, dtype=torch.long)))
    err = geodesic_deg(decoded.double().numpy(), R_allo.double().numpy())
    assert err.max() < 20.0, err


def test_a_shared_output_teaches_every_class_the_turns_one_class_was_shown():
    """Two classes that look alike and share a model frame (as a parent toy and its child do): class 1
    is shown the L at 0 and 180 degrees only, class 0 at all four turns. With one shared set of
    anchor logits class 1 reads 90 and 270 too; with a set per class it cannot."""
    crops, R_allo = turned_l_crops()
    shown = torch.tensor([[0, 0], [1, 0], [2, 0], [3, 0], [0, 1], [2, 1]])  # (turn, class)
    errors = {}
    for shared in (True, False):
        torch.manual_seed(0)
        head = CropRotationHead([np.eye(3)[None]] * 2, size=16, width=4, anchors=512, shared=shared)
        train_head(head, crops, R_allo, shown)
        with torch.no_grad():
            decoded = head.decode(head(crops[[1, 3]], torch.ones(2, dtype=torch.long)))  # class 1 at 90 and 270
        errors[shared] = geodesic_deg(decoded.double().numpy(), R_allo[[1, 3]].double().numpy())
    assert errors[True].max() < 20.0, errors
    assert errors[False].max() > 45.0, errors
    assert sum(p.numel() for p in head.net.head[-1].parameters()) == 2 * 512 * (head.net.head[-1].in_features + 1)


def test_a_crop_head_ppn_gives_its_detections_the_crop_heads_rotation_at_their_own_translation():
    from tests.test_rotation_options import context, one_cube_batch
    from train.ppn.method import SPEC
    from train.run.run_folder import TrainSettings

    torch.manual_seed(0)
    settings = TrainSettings(
        loss_points=200, method_options={"input_size": 64, "rotation_head": "crop", "crop_size": 32}
    )
    method = SPEC.build(SPEC.new_config(settings, 1), context(settings))
    head = method.model.crop_rotation
    assert head is not None and method.log_fields[-1] == "crop_rot"
    with torch.no_grad():
        method.model.confidence[-1].bias.fill_(4.0)  # every cell detects
        head.net.head[-1].bias.copy_(torch.randn(head.net.head[-1].bias.shape) * 5)
    method.model.eval()
    batch = one_cube_batch(64)
    prediction = method.predict(batch.image, batch.K)
    dets = prediction.detections[0]
    assert dets
    d = dets[0]
    diameter = method.objects.classes[0].diameter
    crops, R_ray = crop_instances(batch.image[:1], torch.tensor([0]), batch.K[:1], d.t[None], diameter, 32)
    with torch.no_grad():
        expected = head.rotation(crops, torch.tensor([0]), R_ray)[0]
    torch.testing.assert_close(d.R, expected, atol=1e-5, rtol=0)
    gx, gy = d.cell
    assert float(geodesic_deg(d.R.double().numpy(), prediction.raw.R[0, 0, gy, gx].double().numpy())) > 1.0
