"""The PPN's rotation options: 6D output, direct rotation loss, pose weights, symmetric-early phase, input size."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from batch_factory import instance_batch
from torch import nn

from synthgen.assets.measure import sample_model_points
from synthgen.assets.mesh import AssetMesh
from synthgen.core import geometry as np_geometry
from synthgen.core.geometry import random_rotations
from train.__main__ import _check_resume_options, _parser
from train.data.batch import Batch
from train.data.objects import ObjectClass, ObjectSet
from train.data.pose_stats import PoseStatistics
from train.geometry.conversions import (
    rotation_6d_to_rotation_matrix,
    rotation_matrix_to_quaternion,
    rotation_matrix_to_rotation_6d,
)
from train.method import MethodContext, StepInfo
from train.ppn.decode import PPNPoses, decode_poses
from train.ppn.losses import PPNLossOptions, ppn_loss, rotation_loss
from train.ppn.method import SPEC, PPNMethod, class_symmetry_rotations, config_changes, split_config
from train.ppn.network import PPN, ppn_config
from train.ppn.targets import PPNTargets
from train.run.loop import _load_optimiser, _optimiser
from train.run.run_folder import RunError, TrainSettings

HALF = 0.008  # the 16 mm cube
CORNERS = np.array([[x, y, z] for x in (-HALF, HALF) for y in (-HALF, HALF) for z in (-HALF, HALF)])
QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
RZ90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
T = torch.tensor([0.0, 0.0, 0.3])
OLD_TINY_CONFIG = {"name": "tiny", "input_size": 320, "width": 0.25, "embed_dim": 256, "decoder_width": 0.25,
                   "num_classes": 1}  # fmt: skip


def cube_points(count: int = 1500) -> np.ndarray:
    faces = np.array([tri for a, b, c, d in QUADS for tri in ((a, b, c), (a, c, d))])
    return sample_model_points(AssetMesh(CORNERS, faces), count, seed=0).astype(np.float32)


def cube_objects(symmetries: np.ndarray | None = None) -> ObjectSet:
    """One class, obj_id 1: a bare 16 mm cube (a die without pips), symmetric when `symmetries` is given."""
    syms = np.zeros((0, 4, 4)) if symmetries is None else symmetries
    cube = ObjectClass(1, "cube", float(np.linalg.norm(2 * CORNERS[0])), len(syms) > 0, cube_points(),
                       CORNERS.astype(np.float32), syms)  # fmt: skip
    return ObjectSet((cube,))


def context(settings: TrainSettings | None = None, objects: ObjectSet | None = None) -> MethodContext:
    stats = PoseStatistics({1: [0.0, 0.0, 0.3]}, {1: np.eye(3).tolist()}, {1: 1}, depth_ref=0.3)
    settings = TrainSettings(loss_points=400) if settings is None else settings
    return MethodContext(settings, cube_objects() if objects is None else objects, stats, torch.device("cpu"))


def one_cube_batch(size: int, R: torch.Tensor | None = None, batch: int = 2) -> Batch:
    """`batch` random images at the input size, each with one cube at T (rotation R, default I), camera centred."""
    R = torch.eye(3) if R is None else R
    f = size * 1.2
    K = torch.tensor([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
    gen = torch.Generator().manual_seed(0)
    return instance_batch(
        K.expand(batch, 3, 3).clone(),
        torch.ones(batch, 1, dtype=torch.long),
        R.expand(batch, 1, 3, 3).clone(),
        T.expand(batch, 1, 3).clone(),
        torch.ones(batch, 1, dtype=torch.bool),
        image=torch.rand(batch, 3, size, size, generator=gen),
    )


def poses_and_targets(R_pred: torch.Tensor, t_pred: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor):
    """A one-cell batch: PPNPoses (with the quaternion of R_pred) and its PPNTargets."""
    shape = (1, 1, 1, 1)
    conf = torch.ones(shape)
    quat = rotation_matrix_to_quaternion(R_pred).view(*shape, 4)
    poses = PPNPoses(conf, R_pred.view(*shape, 3, 3), t_pred.view(*shape, 3), torch.zeros(*shape, 2), quat)
    targets = PPNTargets(conf, R_gt.view(*shape, 3, 3), t_gt.view(*shape, 3), torch.zeros(*shape, 2), 0)
    return poses, targets


def loss_of(R_pred, t_pred, options: PPNLossOptions | None = None, **kw) -> dict[str, torch.Tensor]:
    options = PPNLossOptions() if options is None else options
    poses, targets = poses_and_targets(R_pred, t_pred, torch.eye(3), T)
    points = torch.from_numpy(cube_points())[None]
    return ppn_loss(poses, targets, points, torch.tensor([False]), options=options, **kw)


# ----------------------------------------------------------------------------- 6D representation


def test_gram_schmidt_gives_orthonormal_matrices_with_det_plus_one():
    d6 = torch.randn(500, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3
    R = rotation_6d_to_rotation_matrix(d6)
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(500, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(R[:, :, 0], d6[:, :3] / d6[:, :3].norm(dim=1, keepdim=True))  # b1 = a1 / |a1|


def test_a_fresh_6d_ppn_outputs_the_identity_rotation_like_the_quaternion_one():
    torch.manual_seed(0)
    for rotation, key, channels in (("quat", "quat", 4), ("6d", "rot6d", 6)):
        config = dataclasses.replace(ppn_config("tiny", 2), input_size=64, rotation=rotation)
        out = PPN(config).eval()(torch.rand(1, 3, 64, 64))
        assert set(out) == {key, "offset", "depth", "conf"} and out[key].shape == (1, 2, channels, 2, 2)
        poses = decode_poses(out, torch.eye(3)[None], 64, 0.3)
        assert (poses.R - torch.eye(3)).abs().max() < 0.05, rotation
    assert torch.equal(rotation_6d_to_rotation_matrix(torch.tensor([1.0, 0, 0, 0, 1, 0])), torch.eye(3))


def test_the_6d_form_of_a_known_rotation_round_trips():
    R = torch.as_tensor(random_rotations(np.random.default_rng(3), 50))
    torch.testing.assert_close(rotation_6d_to_rotation_matrix(rotation_matrix_to_rotation_6d(R)), R, atol=1e-12, rtol=0)
    # the 6D output of a rotation about z by 90 degrees is its first two columns
    assert rotation_matrix_to_rotation_6d(RZ90).tolist() == [0.0, 1.0, 0.0, -1.0, 0.0, 0.0]


def test_matrix_to_quaternion_matches_synthgen_geometry_including_half_turns():
    rng = np.random.default_rng(4)
    R = np.concatenate([random_rotations(rng, 50), np.diag([1.0, -1, -1])[None], np.diag([-1.0, 1, -1])[None]])
    got = rotation_matrix_to_quaternion(torch.as_tensor(R)).numpy()
    want = np.stack([np_geometry.rotation_matrix_to_quaternion(r) for r in R])
    np.testing.assert_allclose(np.abs((got * want).sum(axis=1)), 1.0, atol=1e-9)  # same rotation, any sign
    assert (got[:, 0] >= 0).all()


# ----------------------------------------------------------------------------- direct rotation loss


def test_the_quaternion_rotation_loss_is_zero_at_the_target_and_equal_for_q_and_minus_q():
    R = torch.as_tensor(random_rotations(np.random.default_rng(5), 20), dtype=torch.float32)
    q = rotation_matrix_to_quaternion(R)
    identity = torch.eye(3).expand(20, 1, 3, 3)
    assert rotation_loss(R, R, identity, q).abs().max() < 1e-6
    other = torch.as_tensor(random_rotations(np.random.default_rng(6), 20), dtype=torch.float32)
    plus, minus = rotation_loss(R, other, identity, q), rotation_loss(R, other, identity, -q)
    assert torch.equal(plus, minus) and (plus > 0).all()
    # a quarter turn: 1 - cos(45 deg)
    assert float(
        rotation_loss(RZ90[None], torch.eye(3)[None], identity[:1], rotation_matrix_to_quaternion(RZ90)[None])
    ) == (pytest.approx(1 - math.cos(math.pi / 4), abs=1e-6))


def test_the_6d_rotation_loss_is_the_squared_frobenius_distance_over_8():
    identity = torch.eye(3).expand(1, 1, 3, 3)
    assert float(rotation_loss(torch.eye(3)[None], torch.eye(3)[None], identity)) == 0.0
    assert float(rotation_loss(RZ90[None], torch.eye(3)[None], identity)) == pytest.approx(0.5)  # (1 - cos 90) / 2
    half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))[None]
    assert float(rotation_loss(half_turn, torch.eye(3)[None], identity)) == pytest.approx(1.0)


def test_the_rotation_loss_of_a_symmetric_class_is_the_minimum_over_its_symmetries():
    quarter = np.eye(4)
    quarter[:3, :3] = RZ90.numpy()
    syms = class_symmetry_rotations(cube_objects(np.stack([quarter])))
    assert syms.shape == (1, 2, 3, 3) and torch.equal(syms[0, 0], torch.eye(3))
    for quat in (rotation_matrix_to_quaternion(RZ90)[None], None):
        assert float(rotation_loss(RZ90[None], torch.eye(3)[None], syms, quat)) < 1e-6
        assert float(rotation_loss(RZ90[None], torch.eye(3)[None], syms[:, :1], quat)) > 0.2


def test_the_rotation_term_is_added_with_its_weight_and_is_off_by_default():
    off = loss_of(RZ90, T)
    on = loss_of(RZ90, T, PPNLossOptions(rot_loss_weight=3.0))
    assert "rot" not in off and float(on["rot"]) == pytest.approx(1 - math.cos(math.pi / 4), abs=1e-6)
    assert float(on["total"]) == pytest.approx(float(off["total"]) + 3.0 * float(on["rot"]), rel=1e-6)


# ----------------------------------------------------------------------------- pose weights, sym-early


def test_pose_weights_scale_the_rotation_and_the_translation_part():
    t_off = T + torch.tensor([0.004, 0.0, 0.002])
    rot = float(loss_of(RZ90, t_off, PPNLossOptions(pose_weights=(1.0, 0.0)))["pose"])
    trans = float(loss_of(RZ90, t_off, PPNLossOptions(pose_weights=(0.0, 1.0)))["pose"])
    assert rot > 1.0 and trans == pytest.approx(1000 * math.hypot(0.004, 0.002), rel=1e-4)
    assert float(loss_of(RZ90, t_off)["pose"]) == pytest.approx(rot + trans, rel=1e-5)
    weighted = float(loss_of(RZ90, t_off, PPNLossOptions(pose_weights=(2.0, 0.5)))["pose"])
    assert weighted == pytest.approx(2.0 * rot + 0.5 * trans, rel=1e-5)


def test_pose_weights_with_the_coupled_loss_are_an_error_naming_the_option():
    with pytest.raises(ValueError, match="pose_weights"):
        loss_of(RZ90, T, PPNLossOptions(pose_weights=(2.0, 1.0)), mode="coupled")
    with pytest.raises(ValueError, match="pose-loss disentangled"):
        PPNMethod(ppn_config("tiny", 1), context(TrainSettings(pose_loss="coupled")), nn.Identity(),
                  PPNLossOptions(pose_weights=(2.0, 1.0)))  # fmt: skip


class FixedOutputs(nn.Module):
    """A stand-in network whose outputs decode to the given raw values whatever the image."""

    def __init__(self, outputs: dict[str, torch.Tensor]):
        super().__init__()
        self.outputs = outputs
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v.expand(len(images), *v.shape[1:]) for k, v in self.outputs.items()}


def test_sym_early_scores_a_quarter_turned_die_near_zero_until_the_fraction_and_not_after():
    size = 64
    config = dataclasses.replace(ppn_config("tiny", 1), input_size=size)
    options = PPNLossOptions(sym_early=0.3, pose_weights=(1.0, 0.0))  # the rotation part alone
    batch = one_cube_batch(size, batch=1)
    probe = PPNMethod(config, context(), FixedOutputs({}), options)
    targets = probe.targets(batch)
    # raw outputs that decode to the true translation and R = Rz(90) at the object's cell
    (_, _, y, x), = targets.object_cells.nonzero().tolist()  # fmt: skip
    off = targets.offset[0, 0, y, x].clamp(1e-4, 1 - 1e-4)
    raw = {"quat": torch.tensor([1.0, 0, 0, 0]).view(1, 1, 4, 1, 1).repeat(1, 1, 1, 2, 2),
           "offset": torch.zeros(1, 1, 2, 2, 2), "depth": torch.zeros(1, 1, 2, 2),
           "conf": torch.zeros(1, 1, 2, 2)}  # fmt: skip
    raw["quat"][0, 0, :, y, x] = rotation_matrix_to_quaternion(RZ90)
    raw["offset"][0, 0, :, y, x] = torch.log(off / (1 - off))
    # depth 0: t_z = depth_ref = 0.3 m, the true depth (the stats have no focal_ref: metric depth)
    method = PPNMethod(config, context(TrainSettings(loss_points=1500)), FixedOutputs(raw), options)
    pose = {s: float(method.loss_terms(batch, targets, StepInfo(s, 100, False))["pose"]) for s in (0, 29, 30, 99)}
    # mm. Early, symmetric: a cube turned by 90 degrees is itself (what is left is the spacing of
    # the sampled points); from step 30 = 0.3 * 100 on, the plain ADD part sees the quarter turn.
    assert pose[0] == pose[29] < 0.6 and pose[30] == pose[99] > 10.0, pose
    assert method.loss_terms(batch, targets, StepInfo(0, 100, False)).keys() == {"total", "pose", "conf"}


def test_sym_early_off_is_the_plain_loss_at_every_step():
    method = PPNMethod(ppn_config("tiny", 1), context(), nn.Identity())
    assert method.loss_options == PPNLossOptions() and method.log_fields == ("pose_mm", "conf")
    early = float(loss_of(RZ90, T, all_symmetric=True)["pose"])
    plain = float(loss_of(RZ90, T)["pose"])
    assert early < 0.6 and plain > 10.0, (early, plain)


# ----------------------------------------------------------------------------- training, configs, CLI

OPTION_CASES = {
    "default": {},
    "6d": {"rotation": "6d"},
    "quat_rot_loss": {"rot_loss_weight": 1.0},
    "6d_rot_loss": {"rotation": "6d", "rot_loss_weight": 1.0},
    "pose_weights": {"pose_weights": [2.0, 0.5]},
    "sym_early": {"sym_early": 0.5},
    "input_96": {"input_size": 96},
    "crop_head": {"rotation_head": "crop", "crop_size": 32},
}


@pytest.mark.parametrize("options", list(OPTION_CASES.values()), ids=list(OPTION_CASES))
def test_one_training_step_and_a_prediction_run_with_each_option(options):
    torch.manual_seed(0)
    settings = TrainSettings(loss_points=200, method_options={"input_size": 64, **options})
    config = SPEC.new_config(settings, 1)
    json.dumps(config)  # stored in run.json
    method = SPEC.build(config, context(settings))
    size = method.input_size
    assert size == options.get("input_size", 64)
    batch = one_cube_batch(size, torch.as_tensor(random_rotations(np.random.default_rng(0)), dtype=torch.float32))
    targets = method.targets(batch)
    assert targets.conf.shape == (2, 1, size // 32, size // 32)
    optimiser = torch.optim.Adam(method.model.parameters(), lr=1e-3)
    for step in range(2):
        terms = method.loss_terms(batch, targets, StepInfo(step, 4, False))
        assert all(torch.isfinite(v) for v in terms.values()), terms
        optimiser.zero_grad()
        terms["total"].backward()
        assert all(torch.isfinite(p.grad).all() for p in method.model.parameters() if p.grad is not None)
        optimiser.step()
    assert ("rot" in terms) == (options.get("rot_loss_weight", 0) > 0)
    assert ("crop_rot" in terms) == (options.get("rotation_head") == "crop")
    assert set(method.log_values({k: float(v.detach()) for k, v in terms.items()})) == set(method.log_fields)
    method.model.eval()
    prediction = method.predict(batch.image, batch.K)
    R = prediction.raw.R.reshape(-1, 3, 3)
    torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3).expand_as(R), atol=1e-4, rtol=0)
    assert all(d.R.shape == (3, 3) for dets in prediction.detections for d in dets)


def test_a_method_config_without_the_new_keys_loads_with_the_old_behaviour():
    assert SPEC.input_size(OLD_TINY_CONFIG) == 320
    arch, options = split_config(OLD_TINY_CONFIG)
    assert arch.rotation == "quat" and options == PPNLossOptions()
    method = SPEC.build(OLD_TINY_CONFIG, context())
    assert "quat" in method.model(torch.rand(1, 3, 320, 320))
    assert method.log_fields == ("pose_mm", "conf")
    # a new run without options stores the old keys unchanged, plus the defaults
    new = SPEC.new_config(TrainSettings(), 1)
    assert {k: new[k] for k in OLD_TINY_CONFIG} == OLD_TINY_CONFIG
    assert {k: new[k] for k in set(new) - set(OLD_TINY_CONFIG)} == {
        "rotation": "quat", "pose_weights": [1.0, 1.0], "rot_loss_weight": 0.0, "sym_early": 0.0,
        "rotation_head": "grid", "crop_size": 64, "crop_schedule": "constant",
    }  # fmt: skip
    assert split_config(OLD_TINY_CONFIG)[0].crop_schedule == "run"  # a stored run without the key
    assert config_changes(OLD_TINY_CONFIG, {"input_size": None, "rotation": "quat", "pose_weights": [1, 1]}) == []


def test_unknown_or_bad_method_config_values_are_errors_naming_them():
    with pytest.raises(ValueError, match="unknown keys \\['colour'\\]"):
        split_config({**OLD_TINY_CONFIG, "colour": 1})
    with pytest.raises(ValueError, match="rotation must be one of"):
        split_config({**OLD_TINY_CONFIG, "rotation": "euler"})
    with pytest.raises(ValueError, match="sym_early"):
        PPNLossOptions(sym_early=1.5)
    with pytest.raises(ValueError, match="input_size must be a positive multiple of 32"):
        SPEC.new_config(TrainSettings(method_options={"input_size": 100}), 1)


def test_the_cli_flags_become_the_method_options_with_todays_defaults():
    parse = _parser().parse_args
    args = parse(["ppn", "--data", "D", "--out", "R"])
    assert (args.input_size, args.rotation, args.rot_loss_weight, args.pose_weights, args.sym_early) == (
        None, "quat", 0.0, (1.0, 1.0), 0.0,
    )  # fmt: skip
    args = parse(["ppn", "--data", "D", "--out", "R", "--input-size", "416", "--rotation", "6d",
                  "--rot-loss-weight", "2", "--pose-weights", "1,0.5", "--sym-early", "0.25"])  # fmt: skip
    assert (args.input_size, args.rotation, args.rot_loss_weight, args.pose_weights, args.sym_early) == (
        416, "6d", 2.0, (1.0, 0.5), 0.25,
    )  # fmt: skip
    for bad in (["--input-size", "100"], ["--pose-weights", "1"], ["--sym-early", "2"], ["--rotation", "euler"]):
        with pytest.raises(SystemExit):
            parse(["ppn", "--data", "D", "--out", "R", *bad])


def test_resuming_with_other_ppn_options_is_an_error_naming_them(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"method": "ppn", "method_config": OLD_TINY_CONFIG}))
    same = {"input_size": None, "rotation": "quat", "rot_loss_weight": 0.0, "pose_weights": [1.0, 1.0],
            "sym_early": 0.0}  # fmt: skip
    _check_resume_options(str(tmp_path), same)
    with pytest.raises(RunError, match="rotation: 'quat' -> '6d'"):
        _check_resume_options(str(tmp_path), {**same, "rotation": "6d"})
    with pytest.raises(RunError, match="input_size: 320 -> 416"):
        _check_resume_options(str(tmp_path), {**same, "input_size": 416})


def test_resuming_a_two_stage_run_compares_its_input_size_only(tmp_path):
    from train.ppn.two_stage import new_config
    from train.run.run_folder import TrainSettings

    config = new_config(TrainSettings(config="cpu"), num_classes=2)
    (tmp_path / "run.json").write_text(json.dumps({"method": "ppn", "method_config": config}))
    same = {"input_size": None, "rotation": "quat", "rot_loss_weight": 0.0, "pose_weights": [1.0, 1.0],
            "sym_early": 0.0}  # fmt: skip
    _check_resume_options(str(tmp_path), same)  # the grid PPN's keys are not looked for in it
    _check_resume_options(str(tmp_path), {**same, "input_size": config["input_size"]})
    with pytest.raises(RunError, match=f"input_size: {config['input_size']} -> 416"):
        _check_resume_options(str(tmp_path), {**same, "input_size": 416})


def test_the_crop_head_gets_its_own_parameter_group_only_with_the_constant_schedule():
    def groups(options):
        method = SPEC.build(SPEC.new_config(TrainSettings(method_options=options), 1), context())
        return method, method.parameter_groups()

    method, [one] = groups({"rotation_head": "crop", "crop_size": 32, "crop_schedule": "run"})
    assert (one.name, one.schedule) == ("ppn", "cosine") and len(one.params) == len(list(method.model.parameters()))
    method, [one] = groups({})  # the grid head: nothing to split
    assert len(one.params) == len(list(method.model.parameters()))
    method, [ppn, head] = groups({"rotation_head": "crop", "crop_size": 32})  # the new-run default
    assert (ppn.schedule, head.name, head.schedule) == ("cosine", "crop_head", "constant")
    ids = [id(p) for p in (*ppn.params, *head.params)]
    assert len(ids) == len(set(ids)) and set(ids) == {id(p) for p in method.model.parameters()}
    assert {id(p) for p in head.params} == {id(p) for p in method.model.crop_rotation.parameters()}


def test_resuming_a_checkpoint_with_other_parameter_groups_is_an_error_naming_them(tmp_path):
    def optimiser(options):
        method = SPEC.build(SPEC.new_config(TrainSettings(method_options=options), 1), context())
        return _optimiser(method, method.model, TrainSettings())

    two = optimiser({"rotation_head": "crop", "crop_size": 32})
    one = optimiser({"rotation_head": "crop", "crop_size": 32, "crop_schedule": "run"})
    with pytest.raises(RunError, match=r"last.pt: the checkpoint's optimiser has parameter groups \['ppn'\], "
                                       r"this run has \['ppn', 'crop_head'\]"):  # fmt: skip
        _load_optimiser(two, one.state_dict(), tmp_path / "last.pt")
    _load_optimiser(one, one.state_dict(), tmp_path / "last.pt")
    assert [(g["name"], g["schedule"]) for g in one.param_groups] == [("ppn", "cosine")]


def _step_grads(method: PPNMethod, batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict]:
    terms = method.loss_terms(batch, method.targets(batch), StepInfo(0, 100, False))
    method.model.zero_grad(set_to_none=True)
    terms["total"].backward()
    return terms, {n: p.grad for n, p in method.model.named_parameters()}


def test_a_zero_weight_grid_rotation_is_not_run_and_the_loss_and_other_gradients_are_unchanged():
    config = dataclasses.replace(ppn_config("tiny", 1), input_size=64)
    options = PPNLossOptions(pose_weights=(0.0, 1.0))  # the grid rotation has weight 0 in the total
    batch = one_cube_batch(64)
    torch.manual_seed(0)
    skipped = PPNMethod(config, context(), PPN(config), options)
    full = PPNMethod(config, context(), PPN(config), options)
    full.model.load_state_dict(skipped.model.state_dict())
    full._skip_grid_rotation = False  # what every step did before: block A run, its result times 0
    full.model.rotation.requires_grad_(True)
    calls = []
    skipped.model.rotation.register_forward_hook(lambda *a: calls.append(1))
    terms, grads = _step_grads(skipped, batch)
    old_terms, old_grads = _step_grads(full, batch)
    assert not calls
    assert {k: float(v.detach()) for k, v in terms.items()} == pytest.approx(
        {k: float(v.detach()) for k, v in old_terms.items()}
    )
    for name, grad in grads.items():
        if name.startswith("rotation."):
            assert grad is None, name
        else:
            torch.testing.assert_close(grad, old_grads[name], rtol=1e-5, atol=1e-8, msg=name)
    assert sum(p.requires_grad for p in skipped.model.rotation.parameters()) == 0


def test_the_grid_rotation_decoder_runs_whenever_it_has_loss_weight():
    config = dataclasses.replace(ppn_config("tiny", 1), input_size=64)
    for options, pose_loss in ((PPNLossOptions(), "disentangled"), (PPNLossOptions(pose_weights=(0.0, 1.0),
                               rot_loss_weight=0.5), "disentangled"), (PPNLossOptions(), "coupled")):  # fmt: skip
        method = PPNMethod(config, context(TrainSettings(loss_points=400, pose_loss=pose_loss)), PPN(config), options)
        _, grads = _step_grads(method, one_cube_batch(64))
        assert all(grads[n] is not None for n in grads if n.startswith("rotation.")), (options, pose_loss)


def test_a_crop_head_run_with_a_zero_weight_grid_rotation_predicts_without_running_it():
    config = dataclasses.replace(ppn_config("tiny", 1), input_size=64, rotation_head="crop")
    symmetries = [np.eye(3)[None]]
    grid = dataclasses.replace(config, rotation_head="grid")
    calls = []
    for cfg, options, runs in ((config, PPNLossOptions(pose_weights=(0.0, 1.0)), False),
                               (grid, PPNLossOptions(pose_weights=(0.0, 1.0)), True),
                               (config, PPNLossOptions(), True)):  # fmt: skip
        model = PPN(cfg, rotation_symmetries=symmetries if cfg.rotation_head == "crop" else None)
        method = PPNMethod(cfg, context(), model, options)
        model.rotation.register_forward_hook(lambda *a: calls.append(1))
        model.eval()
        calls.clear()
        prediction = method.predict(one_cube_batch(64).image, one_cube_batch(64).K)
        assert bool(calls) == runs, (cfg.rotation_head, options)
        assert prediction.raw.R.shape[-2:] == (3, 3)


def test_on_the_cpu_the_network_runs_channels_last_with_the_loss_of_the_standard_layout(monkeypatch):
    import train.ppn.method as ppn_method

    config = dataclasses.replace(ppn_config("tiny", 1), input_size=64)
    batch = one_cube_batch(64)
    torch.manual_seed(0)
    nhwc = PPNMethod(config, context(), PPN(config))
    monkeypatch.setattr(ppn_method, "CPU_CHANNELS_LAST", False)
    nchw = PPNMethod(config, context(), PPN(config))
    nchw.model.load_state_dict(nhwc.model.state_dict())
    weight = nhwc.model.encoder.state_dict()[next(k for k, v in nhwc.model.encoder.state_dict().items() if v.ndim == 4)]
    assert weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
    a, _ = _step_grads(nhwc, batch)
    b, _ = _step_grads(nchw, batch)
    for key in a:  # a layout change alone: the same loss up to float rounding
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)
    prediction = nhwc.predict(batch.image, batch.K)
    torch.testing.assert_close(prediction.raw.conf, nchw.predict(batch.image, batch.K).raw.conf, rtol=1e-4, atol=1e-5)
