"""train.run.run_folder and train.registry without rendering: run.json layouts, models folder, checkpoints,
the method registry, and a toy method trained, resumed-checked and evaluated by the generic loop."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_data import write_dataset

from synthgen.assets.mesh import AssetMesh, write_ply
from synthgen.core.files import TEMP_GLOB
from train.data.pose_stats import PoseStatistics
from train.method import MethodContext, MethodSpec, ParameterGroup, Prediction, StepInfo
from train.ppn.method import PPNMethod
from train.ppn.network import PPN, ppn_config
from train.registry import METHODS, get_method
from train.run.evaluate_run import evaluate_run
from train.run.jobs import EvalJob, TrainJob
from train.run.loop import train_run
from train.run.run_folder import (
    RunError,
    TrainSettings,
    checkpoint_path,
    load_checkpoint,
    load_run,
    models_folder,
    read_run_json,
    save_checkpoint,
)

CUBE_MM = 20.0


def write_models(folder: Path, obj_ids=(1, 2, 3, 4)) -> Path:
    """A BOP models folder of CUBE_MM cubes (millimetres on disk, as synthgen writes them)."""
    folder.mkdir(parents=True, exist_ok=True)
    h = CUBE_MM / 2
    corners = np.array([[x, y, z] for z in (-h, h) for y in (-h, h) for x in (-h, h)])
    faces = [(0, 2, 1), (1, 2, 3), (4, 5, 6), (5, 7, 6), (0, 1, 4), (1, 5, 4),
             (2, 6, 3), (3, 6, 7), (0, 4, 2), (2, 4, 6), (1, 3, 5), (3, 7, 5)]  # fmt: skip
    info = {}
    for obj_id in obj_ids:
        write_ply(folder / f"obj_{obj_id:06d}.ply", AssetMesh(corners, np.array(faces)))
        info[str(obj_id)] = {"diameter": CUBE_MM * 3**0.5, "min_x": -h, "min_y": -h, "min_z": -h,
                             "size_x": CUBE_MM, "size_y": CUBE_MM, "size_z": CUBE_MM}  # fmt: skip
    (folder / "models_info.json").write_text(json.dumps(info))
    return folder


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The 12-sample shards of test_train_data (16x12 images, obj_ids 1..4) with DIR/models."""
    folder = tmp_path_factory.mktemp("toy_dataset")
    write_dataset(folder)
    write_models(folder / "models")
    return folder


# ----------------------------------------------------------------------------- models folder


def test_models_folder_prefers_the_explicit_one_then_the_data_folder_then_the_recorded_one(dataset, tmp_path):
    models = (dataset / "models").resolve()
    other = write_models(tmp_path / "other_models", (1,)).resolve()
    assert models_folder(other, dataset) == other  # --models wins
    assert models_folder(dataset) == models  # a dataset folder: its models/
    assert models_folder(models) == models  # a BOP models folder itself
    assert models_folder(None, dataset, {"models": str(other)}) == models
    assert models_folder(None, "pipe:cat a.tar", {"models": str(other), "data": str(dataset)}) == other
    assert models_folder(None, "file:///x.tar", {"data": str(dataset)}) == models  # run.json without "models"


def test_no_models_folder_is_an_error_saying_what_was_tried_and_to_give_models(tmp_path):
    with pytest.raises(RunError, match=r"--models .*: no models_info.json"):
        models_folder(tmp_path)
    with pytest.raises(RunError, match=r"data pipe:cat a.tar; run.json 'models' /gone.*give --models DIR"):
        models_folder(None, "pipe:cat a.tar", {"models": "/gone"})


# ----------------------------------------------------------------------------- run.json and checkpoints


def test_a_run_json_of_the_older_layout_reads_as_method_ppn(tmp_path):
    config = {"name": "tiny", "input_size": 320, "width": 0.25, "embed_dim": 256, "decoder_width": 0.25}
    (tmp_path / "run.json").write_text(json.dumps({"settings": {}, "ppn_config": config}))
    meta = read_run_json(tmp_path)
    assert meta["method"] == "ppn" and meta["method_config"] == config and "ppn_config" not in meta


def test_a_run_json_naming_no_method_is_an_error_naming_the_file(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"settings": {}}))
    with pytest.raises(RunError, match=r"run.json: neither 'method' nor 'ppn_config'"):
        read_run_json(tmp_path)
    with pytest.raises(RunError, match=r"run.json: missing"):
        read_run_json(tmp_path / "nope")


def test_unknown_settings_in_run_json_are_an_error_naming_them():
    with pytest.raises(RunError, match=r"settings \['warp_drive'\] are unknown"):
        TrainSettings.from_json({"warp_drive": 9})


def test_a_checkpoint_is_written_atomically_and_reads_back(tmp_path):
    path = checkpoint_path(tmp_path, "last")
    save_checkpoint(path, {"model": {"w": torch.arange(3.0)}, "state": {"step": 7}})
    save_checkpoint(path, {"model": {"w": torch.arange(4.0)}, "state": {"step": 8}})
    back = load_checkpoint(path)
    assert back["state"] == {"step": 8} and torch.equal(back["model"]["w"], torch.arange(4.0))
    assert list(path.parent.glob(TEMP_GLOB)) == []
    with pytest.raises(ValueError, match="'last' or 'best'"):
        checkpoint_path(tmp_path, "first")


def test_load_run_reads_a_hand_made_ppn_run_of_the_older_layout(dataset, tmp_path):
    cfg = ppn_config("tiny", 1)
    torch.manual_seed(0)
    model = PPN(cfg)
    settings = TrainSettings(eval_points=100)
    stats = PoseStatistics({2: [0.0, 0.0, 0.5]}, {2: np.eye(3).tolist()}, {2: 1}, depth_ref=0.5, focal_ref=400.0)
    meta = {
        "settings": settings.to_json(),
        "ppn_config": asdict(cfg),
        "obj_ids": [2],
        "pose_statistics": stats.to_json(),
        "max_objects": 8,
        "data": str(dataset),
    }
    (tmp_path / "run.json").write_text(json.dumps(meta))
    save_checkpoint(checkpoint_path(tmp_path, "last"), {"model": model.state_dict()})
    run = load_run(tmp_path, checkpoint="best")  # no best.pt: falls back to last.pt
    assert isinstance(run.method, PPNMethod) and run.method.label == "PPN tiny"
    assert run.checkpoint.name == "last.pt" and run.models == (dataset / "models").resolve()
    assert run.objects.obj_ids == [2] and not run.method.model.training
    for name, value in model.state_dict().items():
        assert torch.equal(run.method.model.state_dict()[name], value), name


# ----------------------------------------------------------------------------- the method registry


def test_an_unknown_method_is_an_error_listing_the_known_ones():
    assert [get_method(name).name for name in ("ppn", "marn", "e2e")] == ["ppn", "marn", "e2e"]
    with pytest.raises(ValueError, match=r"unknown training method 'deepim'; known methods: e2e, marn, ppn"):
        get_method("deepim")


class ToyMethod:
    """A method of a few lines: one conv whose mean regresses the instance count; detects nothing."""

    name = "toy"
    label = "toy net"
    log_fields = ("count_err",)
    detects = True

    def __init__(self, config, context: MethodContext):
        self.config = dict(config)
        self.input_size = int(config["input_size"])
        self.device = context.device
        self.model = torch.nn.Conv2d(3, 1, 3).to(self.device)
        self.steps_seen: list[StepInfo] = []

    def parameter_groups(self):
        return [ParameterGroup("toy", tuple(self.model.parameters()))]

    def sample_hook(self, train):
        return None

    def initialise_new_run(self):
        return None

    def targets(self, batch):
        return batch.valid.float().sum(dim=1)

    def loss_terms(self, batch, targets, step):
        self.steps_seen.append(step)
        err = ((self.model(batch.image.to(self.device)).mean(dim=(1, 2, 3)) - targets.to(self.device)) ** 2).mean()
        return {"total": err, "err": err}

    def log_values(self, terms):
        return {"count_err": terms["err"]}

    def predict(self, images, K):
        return Prediction([[] for _ in range(len(images))])

    def predicted_classes(self, prediction, index, K, translations):
        return None

    def state_dict(self):
        return self.model.state_dict()

    def load_state_dict(self, state):
        self.model.load_state_dict(state)

    def load_weights(self, path):
        raise ValueError(f"{path}: the toy method loads no weights")


TOY = MethodSpec(
    name="toy",
    summary="a test method",
    configs=("small",),
    new_config=lambda settings, num_classes: {"input_size": 32, "num_classes": num_classes},
    input_size=lambda config: int(config["input_size"]),
    build=ToyMethod,
)


def test_a_new_method_trains_validates_and_evaluates_through_the_generic_loop(dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(METHODS, "toy", TOY)
    settings = TrainSettings(batch_size=4, num_workers=0, epochs=2, log_every=1, checkpoint_every=1000,
                             max_val_images=None, eval_points=200, augment=False, shuffle_buffer=0)  # fmt: skip
    run = tmp_path / "run"
    result = train_run(
        TrainJob(str(dataset), run, val=str(dataset), settings=settings, method="toy"),
        progress=False,
        log=lambda s: None,
    )
    assert result == {"step": 6, "stopped": False}
    meta = json.loads((run / "run.json").read_text())
    assert (meta["method"], meta["method_config"]) == ("toy", {"input_size": 32, "num_classes": 4})
    with (run / "log.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames[:8] == ["kind", "step", "epoch", "elapsed_s", "images", "loss", "count_err", "lr"]
    assert [r["step"] for r in rows if r["kind"] == "train"] == ["1", "2", "3", "4", "5", "6"]
    assert [r["step"] for r in rows if r["kind"] == "val"] == ["3", "6"]  # after epoch 1 and at the end
    assert all(float(r["count_err"]) == float(r["loss"]) for r in rows if r["kind"] == "train")
    assert checkpoint_path(run, "best").exists() and (run / "learning_curve.png").exists()
    loaded = load_run(run)
    assert isinstance(loaded.method, ToyMethod) and loaded.method.input_size == 32
    report = evaluate_run(run, EvalJob(str(dataset)), progress=False, log=lambda s: None)["report"]
    assert report["overall"]["pooled"]["n"] == 24 and report["overall"]["pooled"]["add_s_10pct"] == 0.0
    assert (run / "eval" / "records.csv").exists()
    with pytest.raises(RunError, match=r"trains method 'toy', not 'ppn'"):
        train_run(TrainJob(str(dataset), run, settings=settings), progress=False, log=lambda s: None)


def test_the_loop_hands_the_method_the_schedule_and_the_late_phase(dataset, tmp_path, monkeypatch):
    built: list[ToyMethod] = []
    monkeypatch.setitem(METHODS, "toy", replace(TOY, build=lambda c, ctx: built.append(ToyMethod(c, ctx)) or built[-1]))
    settings = TrainSettings(batch_size=4, num_workers=0, epochs=2, log_every=100, late_conf_fraction=0.5,
                             eval_points=200, augment=False)  # fmt: skip
    train_run(
        TrainJob(str(dataset), tmp_path / "run", settings=settings, method="toy"), progress=False, log=lambda s: None
    )
    steps = built[0].steps_seen
    assert [(s.step, s.planned_steps, s.late) for s in steps] == [(i, 6, i >= 3) for i in range(6)]
