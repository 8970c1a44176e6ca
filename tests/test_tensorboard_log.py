"""RUN/tensorboard/ (train.run.tensorboard_log): RunEvents alone, and a real short run read back beside log.csv."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_train_data import write_dataset
from test_train_run_folder import TOY, write_models

from train.registry import METHODS
from train.run.jobs import TrainJob
from train.run.loop import VAL_FIELDS, train_run
from train.run.run_folder import TrainSettings
from train.run.tensorboard_log import RunEvents
from train.run.workflow import train_and_evaluate


def read_events(run: Path) -> EventAccumulator:
    events = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    return events


def scalars(events: EventAccumulator, tag: str) -> dict[int, float]:
    return {e.step: e.value for e in events.Scalars(tag)}


# ----------------------------------------------------------------------------- RunEvents alone


def test_run_events_writes_scalars_under_their_tags_and_an_image_that_read_back(tmp_path):
    picture = np.zeros((12, 20, 3), np.uint8)
    picture[:, :10, 0] = 255
    Image.fromarray(picture).save(tmp_path / "curve.png")
    with RunEvents(tmp_path) as events:
        events.train_row(3, {"loss": 2.5, "pose_mm": 40.0}, lr=1e-3, samples_per_s=12.0)
        events.train_row(6, {"loss": 1.5, "pose_mm": 30.0}, lr=5e-4, samples_per_s=14.0)
        events.validation(6, {"add_s_10pct": 25.0, "class_acc": None})
        events.image("learning_curve", tmp_path / "curve.png", 6)
        events.image("predictions", tmp_path / "missing.png", 6)  # no such file: skipped
    read = read_events(tmp_path)
    assert sorted(read.Tags()["scalars"]) == ["lr", "samples_per_s", "train/loss", "train/pose_mm", "val/add_s_10pct"]
    assert scalars(read, "train/loss") == {3: 2.5, 6: 1.5}
    assert scalars(read, "train/pose_mm") == {3: 40.0, 6: 30.0}
    assert scalars(read, "lr") == pytest.approx({3: 1e-3, 6: 5e-4})
    assert scalars(read, "samples_per_s") == {3: 12.0, 6: 14.0}
    assert scalars(read, "val/add_s_10pct") == {6: 25.0}
    assert read.Tags()["images"] == ["learning_curve"]
    (image,) = read.Images("learning_curve")
    assert (image.step, image.width, image.height) == (6, 20, 12)
    events.close()  # closing twice is fine


def test_a_disabled_or_unused_run_events_writes_nothing(tmp_path):
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "p.png")
    with RunEvents(tmp_path, enabled=False) as events:  # a non-main rank
        events.train_row(1, {"loss": 1.0}, lr=0.1, samples_per_s=1.0)
        events.validation(1, {"add_s_auc": 3.0})
        events.image("predictions", tmp_path / "p.png", 1)
    with RunEvents(tmp_path / "run"):  # a run that fails before logging a row
        pass
    assert not (tmp_path / "tensorboard").exists() and not (tmp_path / "run").exists()


def test_a_resumed_session_hides_what_an_earlier_one_logged_after_the_checkpoint(tmp_path):
    with RunEvents(tmp_path) as events:
        for step in range(1, 7):
            events.train_row(step, {"loss": float(step)})
    with RunEvents(tmp_path) as events:  # resumed from the checkpoint at step 3; steps 4.. again
        events.resume(3)
        for step in range(4, 9):
            events.train_row(step, {"loss": 10.0 * step})
    read = read_events(tmp_path)
    assert [e.step for e in read.Scalars("train/loss")] == list(range(1, 9))
    assert scalars(read, "train/loss") == {1: 1, 2: 2, 3: 3, 4: 40, 5: 50, 6: 60, 7: 70, 8: 80}
    assert len(list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))) == 2


# ----------------------------------------------------------------------------- a real run


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The 12-sample shards of test_train_data with DIR/models (as test_train_run_folder)."""
    folder = tmp_path_factory.mktemp("toy_dataset")
    write_dataset(folder)
    write_models(folder / "models")
    return folder


SETTINGS = TrainSettings(batch_size=4, num_workers=0, epochs=2, log_every=1, checkpoint_every=1000,
                         max_val_images=None, eval_points=200, augment=False, shuffle_buffer=0)  # fmt: skip


def log_rows(run: Path, kind: str) -> list[dict[str, str]]:
    with (run / "log.csv").open(newline="") as f:
        return [r for r in csv.DictReader(f) if r["kind"] == kind]


def test_a_training_run_writes_log_csvs_rows_as_events_with_the_pictures(dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(METHODS, "toy", TOY)
    run = tmp_path / "run"
    result = train_and_evaluate(
        TrainJob(str(dataset), run, val=str(dataset), settings=SETTINGS, method="toy"),
        progress=False,
        log=lambda s: None,
    )
    assert result["step"] == 6
    read = read_events(run)
    train, val = log_rows(run, "train"), log_rows(run, "val")
    steps = [int(r["step"]) for r in train]
    assert steps == [1, 2, 3, 4, 5, 6]
    for tag in ("train/loss", "train/count_err", "lr", "samples_per_s"):
        assert sorted(scalars(read, tag)) == steps, tag
    for field, tag in (("loss", "train/loss"), ("count_err", "train/count_err"), ("lr", "lr")):
        logged = scalars(read, tag)
        assert [logged[s] for s in steps] == pytest.approx([float(r[field]) for r in train], rel=1e-6), field
    assert all(v > 0 for v in scalars(read, "samples_per_s").values())
    val_steps = [int(r["step"]) for r in val]
    assert val_steps == [3, 6]
    logged_val = [k for k in VAL_FIELDS if val[0][k] != ""]
    assert logged_val and sorted(t for t in read.Tags()["scalars"] if t.startswith("val/")) == sorted(
        f"val/{k}" for k in logged_val
    )
    for k in logged_val:
        expected = {s: float(r[k]) for s, r in zip(val_steps, val, strict=True)}
        assert scalars(read, f"val/{k}") == pytest.approx(expected), k
    assert sorted(read.Tags()["images"]) == ["learning_curve", "predictions"]
    with Image.open(run / "predictions.png") as sheet:
        (image,) = read.Images("predictions")
        assert (image.step, image.width, image.height) == (6, *sheet.size)
    assert read.Images("learning_curve")[0].step == 6


def test_a_resumed_run_logs_each_step_once_in_the_same_folder_and_hides_the_stale_ones(dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(METHODS, "toy", TOY)
    run = tmp_path / "run"
    stopped = train_run(
        TrainJob(str(dataset), run, settings=SETTINGS, method="toy"),
        progress=False,
        stop_after_steps=4,
        log=lambda s: None,
    )
    assert stopped == {"step": 4, "stopped": True}
    assert sorted(scalars(read_events(run), "train/loss")) == [1, 2, 3, 4]  # flushed on the stop
    with RunEvents(run) as killed:  # a session killed after logging past its last checkpoint (step 4)
        killed.train_row(5, {"loss": 1e6})
        killed.train_row(6, {"loss": 1e6})
    train_run(TrainJob(str(dataset), run, settings=SETTINGS, method="toy"), progress=False, log=lambda s: None)
    read = read_events(run)
    logged = scalars(read, "train/loss")
    assert [e.step for e in read.Scalars("train/loss")] == [1, 2, 3, 4, 5, 6]
    assert [logged[s] for s in range(1, 7)] == pytest.approx([float(r["loss"]) for r in log_rows(run, "train")])


def test_an_interrupted_run_has_its_events_so_far_on_disk(dataset, tmp_path, monkeypatch):
    """Ctrl-C (KeyboardInterrupt inside step 5) saves the checkpoint; the rows logged so far are events too."""

    class Interrupted(TOY.build):
        def loss_terms(self, batch, targets, step):
            if step.step == 4:
                raise KeyboardInterrupt
            return super().loss_terms(batch, targets, step)

    monkeypatch.setitem(METHODS, "toy", replace(TOY, build=Interrupted))
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train_run(TrainJob(str(dataset), run, settings=SETTINGS, method="toy"), progress=False, log=lambda s: None)
    assert (run / "checkpoints" / "last.pt").exists()
    assert sorted(scalars(read_events(run), "train/loss")) == [1, 2, 3, 4]
