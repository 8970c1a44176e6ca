"""The two-stage PPN (train.ppn.two_stage_network, train.ppn.objectness, train.ppn.crop_pool, train.ppn.two_stage).

Targets against hand-computed cells, decoding as their inverse, the crop residual and the
translation as the inverses of their targets, the focal loss by hand, the pool's rules, and that
each stage learns on a tiny overfit set.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from batch_factory import instance_batch

from train.data.batch import Batch
from train.data.objects import ObjectClass, ObjectSet
from train.data.pose_stats import PoseStatistics
from train.method import MethodContext, StepInfo
from train.ppn.crop_pool import CropPool
from train.ppn.crop_rotation import ray_rotation
from train.ppn.crop_spec import CropSpec, translation_from_centre
from train.ppn.objectness import (
    FOCAL_ALPHA,
    GridPoses,
    decode_grid,
    focal_loss,
    objectness_losses,
    objectness_targets,
    proposals,
)
from train.ppn.two_stage import TwoStageMethod, jitter_from_errors, new_config, read_config
from train.ppn.two_stage_network import SIZE_REF_PX, TwoStageConfig, TwoStagePPN
from train.run.run_folder import TrainSettings

N, S = 128, 4  # input side and grid: 32 px cells
K = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]])


def _t_at(u: float, v: float, z: float) -> list[float]:
    """The translation whose centre projects to pixel (u, v) under K at depth z."""
    return [(u - 63.5) * z / 100.0, (v - 63.5) * z / 100.0, z]


def _targets(ts, diam, valid=None, visib=None):
    t = torch.tensor([ts], dtype=torch.float32)
    m = t.shape[1]
    valid = torch.ones(1, m, dtype=torch.bool) if valid is None else torch.tensor([valid])
    visib = torch.ones(1, m) if visib is None else torch.tensor([visib], dtype=torch.float32)
    return objectness_targets(K[None], t, torch.tensor([diam], dtype=torch.float32), valid, visib, N, S)


def test_positives_are_the_cells_the_projected_radius_covers():
    # Centre at pixel (47.5, 47.5) -> grid (1.5, 1.5), the centre of cell (1, 1). Diameter 0.1 m at
    # z = 0.2 m: s = 100 * 0.1 / 0.2 = 50 px, radius 25 px = 0.78 cells: only cell (1, 1) (the
    # neighbours' centres are 1 cell away).
    g = _targets([_t_at(47.5, 47.5, 0.2)], [0.1])
    assert g.objectness[0].nonzero().tolist() == [[1, 1]]
    assert g.size[0, 0].item() == pytest.approx(50.0)
    assert g.log_size[0, 1, 1].item() == pytest.approx(math.log(50.0 / SIZE_REF_PX))
    assert g.offset[0, 1, 1].tolist() == pytest.approx([0.0, 0.0], abs=1e-5)
    # At z = 0.1 m: s = 100 px, radius 1.56 cells: the 3 x 3 block around (1, 1) and the cells at
    # distance 1 in a line (3, 1), (1, 3); (3, 3) is 2.83 cells away.
    g = _targets([_t_at(47.5, 47.5, 0.1)], [0.1])
    cells = {tuple(c) for c in g.objectness[0].nonzero().tolist()}
    assert cells == {(r, c) for r in range(3) for c in range(3)}
    # offsets: from each cell's centre to the object's centre, in cells
    assert g.offset[0, 0, 2].tolist() == pytest.approx([-1.0, 1.0], abs=1e-5)  # row 0, column 2
    assert (g.owner[0][g.objectness[0] > 0] == 0).all()
    assert g.centre_cell[0, 0].item() == 1 * S + 1


def test_a_shared_cell_goes_to_the_nearer_instance_and_a_hidden_one_is_ignored():
    near, far = _t_at(47.5, 47.5, 0.1), _t_at(79.5, 47.5, 0.15)
    g = _targets([far, near], [0.1, 0.1])
    assert g.owner[0, 1, 1].item() == 1  # the near one's own cell
    assert g.owner[0, 1, 2].item() == 1  # claimed by both, the near one wins
    assert g.offset[0, 1, 2].tolist() == pytest.approx([-1.0, 0.0], abs=1e-5)
    # the near one only 5% visible: its cells are ignored unless the far one claims them
    g = _targets([far, near], [0.1, 0.1], visib=[1.0, 0.05])
    assert g.weight[0, 1, 0].item() == 0.0 and g.objectness[0, 1, 0].item() == 0.0  # the near one's alone
    assert g.owner[0, 1, 1].item() == 0 and g.objectness[0, 1, 1].item() == 1.0  # the far one claims it too
    # NaN (no gt_info) counts as visible; an invalid slot is no target at all
    g = _targets([far, near], [0.1, 0.1], valid=[True, False], visib=[float("nan"), 1.0])
    assert g.objectness[0, 1, 2].item() == 1.0 and g.centre_cell[0, 1].item() == -1


def test_decoding_the_targets_gives_back_the_centre_and_size():
    g = _targets([_t_at(40.0, 70.0, 0.12), _t_at(100.0, 20.0, 0.3)], [0.1, 0.08])
    raw = torch.zeros(1, 4, S, S)
    raw[:, 1:3] = g.offset.permute(0, 3, 1, 2)
    raw[:, 3] = g.log_size
    raw[:, 0] = torch.where(g.objectness > 0, 5.0, -5.0)
    poses = decode_grid(raw, N)
    for m in range(2):
        cells = (g.owner[0] == m) & (g.objectness[0] > 0)
        assert cells.any()
        assert torch.allclose(poses.centre[0][cells], g.uv[0, m].expand(int(cells.sum()), 2), atol=1e-4)
        assert torch.allclose(poses.size[0][cells], g.size[0, m].expand(int(cells.sum())), rtol=1e-5)
    assert objectness_losses(raw, g)["offset"].item() == pytest.approx(0.0, abs=1e-6)
    props = proposals(poses, 0.5)[0]  # every covered cell predicts the same centre: one proposal each
    assert len(props.score) == 2


def test_focal_loss_by_hand():
    logits = torch.tensor([[2.0, -1.0, 0.0]])
    target = torch.tensor([[1.0, 0.0, 0.0]])
    weight = torch.tensor([[1.0, 1.0, 0.0]])
    p = torch.sigmoid(torch.tensor([2.0, -1.0]))
    pos = FOCAL_ALPHA * (1 - p[0]) ** 2 * -torch.log(p[0])
    neg = (1 - FOCAL_ALPHA) * p[1] ** 2 * -torch.log(1 - p[1])
    assert focal_loss(logits, target, weight).item() == pytest.approx(float(pos + neg), rel=1e-5)


def test_crop_residual_and_translation_invert_their_targets():
    Kb = torch.tensor([[260.0, 0, 160], [0, 350.0, 158], [0, 0, 1]]).expand(3, 3, 3)
    t = torch.tensor([[0.05, -0.02, 0.4], [-0.1, 0.03, 0.8], [0.0, 0.0, 0.25]])
    d = torch.tensor([0.05, 0.1, 0.03])
    uvw = (Kb @ t[..., None])[..., 0]
    uv = uvw[:, :2] / uvw[:, 2:]
    size = (260.0 * 350.0) ** 0.5 * d / t[:, 2]
    assert torch.allclose(translation_from_centre(Kb, uv, size, d), t, atol=1e-6)
    spec = CropSpec(torch.zeros(3, dtype=torch.long), Kb, uv + torch.tensor([5.0, -3.0]), size * 1.2)
    back_uv, back_size = spec.apply_residual(spec.residual_targets(uv, size))
    assert torch.allclose(back_uv, uv, atol=1e-4) and torch.allclose(back_size, size, rtol=1e-5)


def test_jitter_follows_the_measured_errors_within_its_range():
    assert jitter_from_errors(0.08, 0.04) == pytest.approx((0.08 * math.sqrt(math.pi / 2), 0.04 * 1.2533), rel=1e-3)
    assert jitter_from_errors(0.0, 9.0) == (0.03, 0.25)


def test_pool_keeps_recent_visible_instances_and_samples_across_images():
    pool = CropPool(capacity=3, min_visib=0.3)
    gen = torch.Generator().manual_seed(0)
    for i in range(5):
        images = torch.full((1, 3, 8, 8), i / 10)
        eligible = torch.tensor([[True, True, False]])
        visib = torch.tensor([[0.9, 0.2, 1.0]])  # the second too hidden, the third no target
        classes = torch.tensor([[i, 0, 0]])
        z = torch.zeros(1, 3)
        pool.add(images, K[None], classes, torch.eye(3).expand(1, 3, 3, 3), torch.zeros(1, 3, 3), eligible, visib,
                 torch.zeros(1, 3, 2), z, torch.zeros(1, 3, 2), z)  # fmt: skip
    assert len(pool) == 3 and pool.instances == 3
    sample = pool.sample(10, gen)
    assert sorted(sample.classes.tolist()) == [2, 3, 4]  # the last three images' visible instance
    assert sample.images.dtype == torch.uint8 and sample.images.shape[0] == 3
    assert CropPool(2, 0.3).sample(4, gen) is None


def _two_classes() -> ObjectSet:
    corners = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.03, 0.03)], np.float32)
    points = np.random.default_rng(0).uniform(-0.03, 0.03, (200, 3)).astype(np.float32)
    none = np.zeros((0, 4, 4))
    d = float(np.linalg.norm(corners[0] * 2))
    return ObjectSet(tuple(ObjectClass(i + 1, f"box{i}", d, False, points, corners, none) for i in range(2)))


def _square_batch(seed: int, images: int = 8) -> Batch:
    """Images with one red (class 1) or blue (class 2) square each, at a random place and depth."""
    rng = np.random.default_rng(seed)
    img = torch.from_numpy(rng.uniform(0.3, 0.5, (images, 3, N, N)).astype(np.float32))
    t = torch.zeros(images, 2, 3)
    ids = torch.zeros(images, 2, dtype=torch.long)
    valid = torch.zeros(images, 2, dtype=torch.bool)
    for b in range(images):
        u, v, z = rng.uniform(30, 98), rng.uniform(30, 98), rng.uniform(0.15, 0.25)
        t[b, 0] = torch.tensor(_t_at(u, v, z))
        ids[b, 0], valid[b, 0] = 1 + b % 2, True
        half = int(100 * 0.06 / z / 2)
        colour = torch.tensor([1.0, 0, 0] if b % 2 == 0 else [0, 0, 1.0])
        img[b, :, int(v) - half : int(v) + half, int(u) - half : int(u) + half] = colour[:, None, None]
    R = torch.eye(3).expand(images, 2, 3, 3).clone()
    return instance_batch(K.expand(images, 3, 3).clone(), ids, R, t, valid, image=img, visib_fract=valid.float())


def _method(**options) -> TwoStageMethod:
    objects = _two_classes()
    stats = PoseStatistics({1: [0, 0, 0.2], 2: [0, 0, 0.2]}, {1: np.eye(3).tolist(), 2: np.eye(3).tolist()},
                           {1: 1, 2: 1}, depth_ref=0.2)  # fmt: skip
    config = TwoStageConfig(num_classes=2, input_size=N, crops_per_step=16, pool_images=16, anchors=64, **options)
    context = MethodContext(TrainSettings(), objects, stats, torch.device("cpu"))
    return TwoStageMethod(config, context)


@pytest.mark.parametrize("roll", [0.0, 180.0])
def test_both_stages_learn_a_tiny_overfit_set(roll):
    torch.manual_seed(0)
    method = _method(crop_roll_deg=roll)
    batch = _square_batch(1)
    targets = method.targets(batch)
    optimiser = torch.optim.Adam(method.model.parameters(), lr=2e-3)
    losses = []
    for step in range(80):
        terms = method.loss_terms(batch, targets, StepInfo(step, 80, False))
        optimiser.zero_grad()
        terms["total"].backward()
        optimiser.step()
        losses.append({k: float(v.detach()) for k, v in terms.items()})
    first, last = losses[1], losses[-1]  # step 0 has no crops yet (an empty pool)
    for key in ("objectness", "offset", "size", "class", "residual"):
        assert last[key] < 0.5 * first[key], (key, first[key], last[key])
    method.model.eval()
    prediction = method.predict(batch.image, batch.K)
    found = sum(
        any(d.class_index == int(batch.obj_ids[b, 0]) - 1 for d in dets) for b, dets in enumerate(prediction.detections)
    )
    assert found >= 7  # of 8
    classes = [method.predicted_classes(prediction, b, batch.K[b], [batch.t[b, 0].numpy()])[0] for b in range(8)]
    assert classes == [b % 2 for b in range(8)]


def test_model_and_method_shapes():
    method = _method()
    model: TwoStagePPN = method.model
    out = model(torch.zeros(2, 3, N, N), crops=torch.zeros(5, 3, 64, 64))
    assert out["grid"].shape == (2, 4, S, S)
    assert out["class_logits"].shape == (5, 2) and out["rot_logits"].shape == (5, 2, 64)
    assert out["residual"].shape == (5, 3)
    with pytest.raises(ValueError, match=r"expects images \(B, 3, 128, 128\)"):
        model(torch.zeros(1, 3, 96, 96))
    with pytest.raises(ValueError, match="crops_per_step"):
        TwoStageConfig(crops_per_step=0)
    # the first step has an empty pool: stage 2's terms are 0 and still part of the graph
    batch = _square_batch(2, images=2)
    terms = method.loss_terms(batch, method.targets(batch), StepInfo(0, 10, False))
    assert terms["class"].item() == 0.0 and terms["total"].requires_grad
    assert len(method.pool) == 2
    poses = GridPoses(torch.zeros(1, S, S), torch.zeros(1, S, S, 2), torch.ones(1, S, S))
    assert len(proposals(poses, 0.5)[0].score) == 0


def test_turned_training_crops_carry_their_roll_into_the_rotation_target():
    method = _method(crop_roll_deg=90.0)
    batch = _square_batch(3, images=4)
    method.loss_terms(batch, method.targets(batch), StepInfo(0, 10, False))  # fills the pool
    _, sample, spec = method._training_crops(StepInfo(1, 10, False))
    assert spec.roll is not None and float(spec.roll.abs().max()) <= math.pi / 2
    assert float(spec.roll.abs().max()) > 0.1  # drawn, not all zero
    R_ray = ray_rotation(spec.K.double(), spec.uv.double())
    c, s = spec.roll.double().cos(), spec.roll.double().sin()
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    Rz = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=1).view(-1, 3, 3)
    torch.testing.assert_close(spec.allocentric(sample.R).double(), Rz.transpose(1, 2) @ R_ray.transpose(1, 2)
                               @ sample.R.double(), atol=1e-6, rtol=0)  # fmt: skip
    plain = _method()
    plain.loss_terms(batch, plain.targets(batch), StepInfo(0, 10, False))
    assert plain._training_crops(StepInfo(1, 10, False))[2].roll is None
    with pytest.raises(ValueError, match=r"crop_roll_deg must be a number in \[0, 180\], got 270"):
        TwoStageConfig(crop_roll_deg=270)


def test_a_new_run_turns_its_crops_and_shares_its_anchors_only_across_several_classes():
    settings = TrainSettings()
    several, one = read_config(new_config(settings, 12)), read_config(new_config(settings, 1))
    assert several.crop_roll_deg == one.crop_roll_deg == 180.0
    assert (several.rotation_output, one.rotation_output) == ("shared", "per_class")
    assert several.crops_per_step == 8 * settings.batch_size


def test_a_shared_rotation_output_gives_every_class_the_same_logits_and_stored_runs_stay_per_class():
    shared = _method(rotation_output="shared").model
    out = shared(torch.zeros(1, 3, N, N), crops=torch.rand(5, 3, 64, 64))
    assert out["rot_logits"].shape == (5, 2, 64)
    torch.testing.assert_close(out["rot_logits"][:, 0], out["rot_logits"][:, 1])
    assert shared.crop_net.net.head[-1].out_features == 64
    assert _method().model.crop_net.net.head[-1].out_features == 2 * 64
    config = dataclasses.asdict(TwoStageConfig(num_classes=2))
    del config["rotation_output"]  # a run.json written before the option
    assert read_config(config).rotation_output == "per_class"
    with pytest.raises(ValueError, match=r"rotation_output must be one of \('per_class', 'shared'\), got 'both'"):
        TwoStageConfig(rotation_output="both")


def test_assignment_recall_ranks_centre_cells_against_the_empty_ones():
    g = _targets([_t_at(47.5, 47.5, 0.2), _t_at(111.5, 111.5, 0.2)], [0.1, 0.1])
    logits = torch.full((1, S, S), -3.0)
    logits[0, 1, 1] = 2.0  # the first instance's centre cell: above the threshold and every empty cell
    logits[0, 3, 3] = -3.5  # the second's: below the empty cells
    from train.ppn.two_stage import assignment_recall

    out = assignment_recall(logits, g, 0.5)
    assert out["recall_p99"].item() == 0.5 and out["recall_threshold"].item() == 0.5


def test_heads_figure_has_one_panel_per_logged_term(tmp_path):
    from PIL import Image

    from train.evaluation.plot import plot_heads

    log = tmp_path / "log.csv"
    log.write_text(
        "kind,step,epoch,elapsed_s,images,loss,class,rot,lr,late\n"
        "train,10,0,1,16,3.0,2.5,6.0,0.001,0\ntrain,20,0,2,32,2.0,1.5,5.0,0.001,0\nval,20,0,3,,,,,,\n"
    )
    png = plot_heads(log, tmp_path / "heads.png", chance={"class": math.log(12)}, columns=2, panel=(100, 80))
    assert Image.open(png).size == (200, 160)  # loss, class, rot: 3 panels in 2 columns
    pixels = np.asarray(Image.open(png).convert("RGB"))
    assert ((pixels == [214, 39, 40]).all(axis=-1)).any()  # the dashed chance line
    png = plot_heads(log, tmp_path / "none.png", columns=2, panel=(100, 80))
    assert not ((np.asarray(Image.open(png).convert("RGB")) == [214, 39, 40]).all(axis=-1)).any()
