"""MARN trained and scored: perturbed samples rendered in the loader, L_ref, the refinement loop, the CLI.

The heavy path is real and small: 8 Mitsuba-rendered smoke images (dice), crops rendered by
train.marn.crop_render at 64 x 64, a tiny MARN trained for a few steps.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from smoke_dataset import render_smoke_dataset

from train.__main__ import main
from train.data.objects import load_object_set
from train.data.streams import StreamOptions, make_loader
from train.marn.crop_window import crop_windows, cut_crops
from train.marn.method import SPEC, MARNOptions
from train.marn.pose_update import pose_delta
from train.marn.refine_samples import RefineSamples, perturb_pose, process_renderer
from train.marn.refiner import RefineCrops, refine, render_crops
from train.method import MethodContext, StepInfo
from train.ppn.losses import model_point_distance
from train.run.run_folder import TrainSettings

SIZE = 64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """8 rendered smoke images (Mitsuba, dice) in 2 shards of 4: train, val."""
    return render_smoke_dataset(tmp_path_factory.mktemp("marn_dataset"))


def _objects(dataset: Path):
    return load_object_set(dataset / "models", [1], 500, 0)


def _hook(dataset: Path, rotation_deg=(5.0, 45.0), shift=(0.0, 1.0)) -> RefineSamples:
    c = _objects(dataset).classes[0]
    return RefineSamples(str(dataset / "models"), [1], c.box_corners[None], np.array([c.diameter]), SIZE,
                         rotation_deg=rotation_deg, shift=shift, min_visib=0.5)  # fmt: skip


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)))


def test_perturbations_stay_within_the_methods_ranges():
    rng = np.random.default_rng(0)
    R, t, d = np.eye(3), np.array([0.01, -0.02, 0.3]), 0.028
    angles, shifts = [], []
    for _ in range(300):
        R0, t0 = perturb_pose(R, t, d, rng)
        angles.append(_angle_deg(R0, R))
        shifts.append(np.linalg.norm(t0 - t) / d)
        assert np.allclose(R0 @ R0.T, np.eye(3), atol=1e-9) and np.linalg.det(R0) > 0
    assert 5.0 - 1e-6 <= min(angles) and max(angles) <= 45.0 + 1e-6 and max(angles) > 40  # spans the range
    assert min(shifts) >= 0 and max(shifts) <= 1.0 + 1e-9 and max(shifts) > 0.9
    with pytest.raises(ValueError, match="rotation_deg must be a range"):
        perturb_pose(R, t, d, rng, rotation_deg=(45.0, 5.0))


def test_l_ref_is_the_point_distance_and_adds_forgives_a_symmetry():
    pts = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]]) * 0.01
    eye, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]])
    shifted = t + torch.tensor([[0.003, 0.004, 0.0]])  # 5 mm
    assert model_point_distance(eye, shifted, eye, t, pts, torch.tensor([False])).item() == pytest.approx(0.005)
    half_turn = torch.tensor([[[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]])  # maps the point set onto itself
    assert model_point_distance(half_turn, t, eye, t, pts, torch.tensor([False])).item() == pytest.approx(
        0.02
    )  # every point goes to -p: 2 cm
    assert model_point_distance(half_turn, t, eye, t, pts, torch.tensor([True])).item() == pytest.approx(0.0, abs=1e-9)


class _Exact(torch.nn.Module):
    """A stand-in MARN that outputs the exact residual to a target (or none)."""

    def __init__(self, R_gt, t_gt, K, side, zero=False):
        super().__init__()
        self.target, self.K, self.side, self.zero = (R_gt, t_gt), K, side, zero
        self.poses: list = []

    def forward(self, image, render):
        R, t = self.poses[-1]
        dq, dt = pose_delta(R, t, *self.target, self.K, "deepim", crop_side=self.side)
        if self.zero:
            dq, dt = torch.tensor([[1.0, 0, 0, 0]]).expand_as(dq), torch.zeros_like(dt)
        return {"delta_quat": dq, "delta_t": dt, "flow": None, "attention": None}


@pytest.mark.parametrize("zero", [False, True])
def test_refine_chains_iterations_from_each_previous_pose(zero):
    K = torch.tensor([[[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]])
    R_gt, t_gt = torch.eye(3)[None], torch.tensor([[0.02, 0.01, 0.4]])
    R0 = torch.from_numpy(perturb_pose(np.eye(3), t_gt[0].numpy(), 0.03, np.random.default_rng(1))[0]).float()[None]
    t0 = t_gt + torch.tensor([[0.01, -0.005, 0.02]])
    marn = _Exact(R_gt, t_gt, K, torch.tensor([80.0]), zero)

    def crops_at(R, t):
        marn.poses.append((R, t))
        return RefineCrops(torch.zeros(1, 3, SIZE, SIZE), torch.zeros(1, 3, SIZE, SIZE),
                           torch.tensor([80.0]))  # fmt: skip

    poses = refine(marn, crops_at, K, R0, t0, iterations=3)
    assert len(poses) == 4 and torch.equal(poses[0][0], R0) and torch.equal(poses[0][1], t0)
    for R, t in poses[1:]:
        if zero:  # no residual: every iteration returns the input pose
            assert torch.allclose(R, R0, atol=1e-6) and torch.allclose(t, t0, atol=1e-7)
        else:  # the exact residual: the truth after one iteration, and it stays there
            assert torch.allclose(R, R_gt, atol=1e-5) and torch.allclose(t, t_gt, atol=1e-6)
    assert len(marn.poses) == 3 and all(not R.requires_grad for R, _ in marn.poses)


@pytest.mark.slow
def test_a_crop_rendered_at_the_true_pose_matches_the_images_object_better_than_a_perturbed_one(dataset):
    """The silhouette of the render at the true pose against the dataset's visible mask, in the same window."""
    objects = _objects(dataset)
    c = objects.classes[0]
    renderer = process_renderer(None, 4)
    options = StreamOptions(decode_masks=True)
    loader = make_loader(dataset, batch_size=4, num_workers=0, split=None, shuffle_shards=False, options=options)
    rng = np.random.default_rng(3)
    checked = 0
    for batch in loader:
        for b in range(len(batch.key)):
            for i in np.flatnonzero(batch.valid[b].numpy()):
                if batch.visib_fract[b, i] < 0.9:
                    continue
                R, t, K = batch.R[b, i][None].double(), batch.t[b, i][None].double(), batch.K[b][None]
                windows = crop_windows(R, t, K.double(), torch.from_numpy(c.box_corners).double(), SIZE)
                mask = cut_crops(batch.masks_visib[b, i][None, None].float(), windows)[0, 0] > 0.5
                R_p, t_p = perturb_pose(R[0].numpy(), t[0].numpy(), c.diameter, rng, (20.0, 20.0), (0.15, 0.15))
                ious = []
                for pose in ((R, t), (torch.from_numpy(R_p)[None], torch.from_numpy(t_p)[None])):
                    req_windows = replace(windows, K_crop=windows.K_crop.float())
                    render = render_crops(renderer.render_many, str(dataset / "models"), [1], *pose, req_windows)
                    drawn = render[0].amax(dim=0) > 0.02
                    ious.append(float((drawn & mask).sum()) / float((drawn | mask).sum()))
                assert ious[0] > 0.85 and ious[0] > ious[1] + 0.1, ious
                checked += 1
    assert checked >= 2


def _method(dataset: Path, **options):
    settings = TrainSettings(loss_points=200, method_options={"flow_freeze_epochs": 0, **options})
    # MARN reads no pose statistics (PPN's reference depth and focal length)
    context = MethodContext(settings, _objects(dataset), None, torch.device("cpu"), str(dataset / "models"))
    return SPEC.build(SPEC.new_config(settings, 1), context)


@pytest.mark.slow
def test_a_few_training_steps_reduce_l_ref_on_a_fixed_batch(dataset):
    torch.manual_seed(0)
    method = _method(dataset)
    loader = make_loader(dataset, batch_size=4, num_workers=0, split=None, shuffle_shards=False,
                         options=StreamOptions(sample_hook=method.sample_hook(True)))  # fmt: skip
    batch = next(iter(loader))
    assert batch.extras["ref_valid"].any()
    optimiser = torch.optim.Adam(method.model.parameters(), lr=1e-3)
    method.model.train()
    losses = []
    for step in range(25):
        terms = method.loss_terms(batch, None, StepInfo(step, 25, False, epoch=0))
        optimiser.zero_grad()
        terms["total"].backward()
        optimiser.step()
        losses.append(float(terms["ref"].detach()))
    assert losses[0] == pytest.approx(float(terms["start"]), rel=0.05)  # a fresh MARN barely moves the pose
    assert np.mean(losses[-3:]) < 0.7 * losses[0], losses


def test_flownet_is_frozen_for_the_first_epochs_then_trained(dataset, monkeypatch):
    method = _method(dataset, flow_freeze_epochs=2)
    calls = []
    monkeypatch.setattr(method.model, "set_flow_trainable", calls.append)
    monkeypatch.setattr(method, "rows", lambda batch: [])  # a batch without a crop row
    for epoch in (0, 1, 2, 3):
        method.loss_terms({}, None, StepInfo(0, 10, False, epoch=epoch))
    assert calls == [False, False, True, True]


def test_marn_options_are_checked_and_stored(dataset):
    method = _method(dataset, variant="v2", update="plain", window="fixed")
    assert (
        method.config["variant"] == "v2" and method.config["update"] == "plain" and method.config["window"] == "fixed"
    )
    assert method.model.attention is None and method.model.flownet is not None
    with pytest.raises(ValueError, match="MARN update must be one of"):
        MARNOptions(update="sideways")
    with pytest.raises(ValueError, match="unknown \\['colour'\\]"):
        SPEC.new_config(TrainSettings(method_options={"colour": 1}), 1)


@pytest.mark.slow
def test_the_marn_command_trains_and_eval_refine_scores_every_iteration(dataset, tmp_path, capsys):
    run = tmp_path / "marn"
    assert main(["marn", "--data", str(dataset), "--out", str(run), "--epochs", "1", "--batch-size", "2",
                 "--workers", "0", "--crop-size", "64", "--flow-freeze-epochs", "0", "--no-progress"]) == 0  # fmt: skip
    meta = json.loads((run / "run.json").read_text())
    assert meta["method"] == "marn" and meta["method_config"]["crop_size"] == 64
    assert (run / "checkpoints" / "last.pt").exists()
    assert main(["eval", "--run", str(run), "--data", str(dataset), "--refine", "2", "--no-progress"]) == 0
    report = json.loads((run / "eval" / "refine_report.json").read_text())
    assert len(report["iterations"]) == 3 and report["images"] == 4
    n = report["iterations"][0]["overall"]["class_mean"]["n"]
    assert n >= 1 and all(r["overall"]["class_mean"]["n"] == n for r in report["iterations"])
    text = (run / "eval" / "refine_tables.md").read_text()
    assert "| 0 |" in text and "| 2 |" in text and "median ADD (mm) by iteration" in text
    assert "perturbed ground truth refined 2 times" in capsys.readouterr().out
    # resuming with other MARN options is refused, naming them (as for PPN)
    assert main(["marn", "--data", str(dataset), "--out", str(run), "--variant", "v2", "--no-progress"]) == 2
    assert "other MARN options (variant: 'v4' -> 'v2')" in capsys.readouterr().err
    # a refiner detects nothing: the detection commands say so and which command scores it
    for command in (["eval", "--run", str(run), "--data", str(dataset)],
                    ["show", "--run", str(run), "--data", str(dataset), "--out", str(tmp_path / "s.png")]):  # fmt: skip
        assert main([*command, "--no-progress"] if command[0] == "eval" else command) == 2
        assert "refines given poses and detects nothing" in capsys.readouterr().err


@pytest.mark.slow
def test_ppn_detections_refined_keep_their_matches_and_a_fresh_marn_barely_moves_them(dataset):
    """The oracle PPN (exact poses) through detection_records: iteration 0 is exact, every iteration scores
    every instance, and an untrained MARN (near-zero residual) moves the poses by well under a millimetre."""
    from ppn_oracle import oracle_ppn

    from train.run.refine_eval import detection_records

    small = make_loader(dataset, batch_size=4, num_workers=0, split="val", shuffle_shards=False, input_size=320)
    full = make_loader(dataset, batch_size=4, num_workers=0, split="val", shuffle_shards=False)
    ppn, _, _ = oracle_ppn(list(small), dataset / "models", 500)
    marn = _method(dataset)
    marn.model.eval()
    renderer = process_renderer(None, 4)
    records, seconds, images = detection_records(ppn, marn, (small, full), 2, renderer.render_many, progress=False)
    assert images == 4 and len(records) == 3 and seconds["ppn_s"] > 0 and seconds["refine_s"] > 0
    n = sum(int(b.valid.sum()) for b in full)
    assert all(len(r) == n for r in records)
    detected = [r["add_m"] is not None for r in records[0]]  # NMS may drop a die hidden behind another
    assert sum(detected) >= n - 1 and all(r["add_m"] < 1e-6 for r in records[0] if r["add_m"] is not None)
    for r0, r2 in zip(records[0], records[2], strict=True):  # the same instance, refined twice
        assert r0["key"] == r2["key"] and (r0["add_m"] is None) == (r2["add_m"] is None)
        assert r2["add_m"] is None or r2["add_m"] < 1e-3
