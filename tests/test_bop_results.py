"""`python -m train eval --bop-results FILE.csv`: every detection in the BOP challenge results CSV.

The file is parsed here exactly as bop_toolkit_lib.inout.load_bop_results reads it (bop19), and its
rows are checked against the detections the evaluation saw: obj_id (not the class index), R, t in
millimetres (against the gt.json stored in the shards), score and the per-image time. No training:
a perfect predictor (the approach of tests/test_train_run.py) goes through the evaluation path.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from ppn_oracle import oracle_ppn
from smoke_dataset import render_smoke_dataset

from synthgen.dataset.manifest import dataset_shards
from synthgen.dataset.shards import iter_shard
from train.__main__ import main
from train.evaluation.evaluate import bop_image_ids, bop_result_rows, write_bop_results
from train.method import Detection
from train.run.jobs import TrainJob


def load_bop_results(path: Path) -> list[dict]:
    """bop_toolkit_lib.inout.load_bop_results (version "bop19"), re-implemented line for line."""
    results = []
    header = "scene_id,im_id,obj_id,score,R,t,time"
    with open(path) as f:
        line_id = 0
        for line in f:
            line_id += 1
            if line_id == 1 and header in line:
                continue
            elems = line.split(",")
            if len(elems) != 7:
                raise ValueError(f"A line does not have 7 comma-sep. elements: {line}")
            results.append({
                "scene_id": int(elems[0]),
                "im_id": int(elems[1]),
                "obj_id": int(elems[2]),
                "score": float(elems[3]),
                "R": np.array(list(map(float, elems[4].split())), np.float64).reshape((3, 3)),
                "t": np.array(list(map(float, elems[5].split())), np.float64).reshape((3, 1)),
                "time": float(elems[6]),
            })  # fmt: skip
    return results


def _detection(k: int, conf: float, R: np.ndarray, t_m: list[float]) -> Detection:
    return Detection(k, conf, torch.as_tensor(R, dtype=torch.float32), torch.tensor(t_m), (0, 0))


def test_rows_carry_the_bop_obj_id_mm_and_the_key_ids_and_the_file_is_bop_toolkit_text(tmp_path):
    objects = SimpleNamespace(classes=[SimpleNamespace(obj_id=3), SimpleNamespace(obj_id=7)])
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    dets = [_detection(1, 0.75, R, [0.01, -0.02, 0.5]), _detection(0, 0.5, np.eye(3), [0.0, 0.0, 0.25])]
    rows = bop_result_rows("000012_000034", dets, objects, 0.125)
    rows += bop_result_rows("000002_000000", [], objects, 0.5)  # an image without detections adds no row
    path = tmp_path / "out" / "res.csv"
    path.parent.mkdir()
    write_bop_results(rows, path)
    text = path.read_text()
    lines = text.split("\n")
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 3 and not text.endswith("\n")
    assert lines[2] == "12,34,3,0.5,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,0.0 0.0 250.0,0.125"
    parsed = load_bop_results(path)
    assert [(r["scene_id"], r["im_id"], r["obj_id"], r["score"], r["time"]) for r in parsed] == [
        (12, 34, 7, 0.75, 0.125), (12, 34, 3, 0.5, 0.125)
    ]  # fmt: skip
    np.testing.assert_allclose(parsed[0]["R"], R)
    np.testing.assert_allclose(parsed[0]["t"], [[10.0], [-20.0], [500.0]], rtol=1e-6)
    write_bop_results(bop_result_rows("000001_000002", dets[:1], objects), path)  # time unknown: -1
    assert load_bop_results(path)[0]["time"] == -1.0
    assert bop_image_ids("000007_000123") == (7, 123)
    with pytest.raises(ValueError, match=r"sample key 'scene1/img3'.*SSSSSS_IIIIII"):
        bop_result_rows("scene1/img3", dets, objects)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """8 rendered smoke images (Mitsuba) in 2 shards of 4: train = global shard 0, val = global shard 1."""
    return render_smoke_dataset(tmp_path_factory.mktemp("bop_results_dataset"))


@pytest.mark.slow
def test_a_perfect_predictor_writes_every_detection_as_bop_results(dataset, tmp_path):
    from torch.utils.data import DataLoader

    from train.data.batch import collate_samples
    from train.data.streams import ShardStream, StreamOptions
    from train.data.transforms import resize_to_input
    from train.evaluation.evaluate import evaluate_model
    from train.ppn.network import ppn_config

    cfg = ppn_config("tiny", 1)
    options = StreamOptions(transform=lambda d, rng: resize_to_input(d, cfg.input_size))
    stream = ShardStream(str(dataset), split=None, shuffle_shards=False, options=options)
    batches = list(DataLoader(stream, batch_size=3, collate_fn=collate_samples))  # 3 + 3 + 2 images, both splits
    method, objects, stats = oracle_ppn(batches, dataset / "models", n_points=500)
    seen: list = []  # the detections of each batch, as the evaluation got them

    class Recording:
        def __init__(self, inner):
            self.inner = inner

        def predict(self, images, K):
            prediction = self.inner.predict(images, K)
            seen.append(prediction.detections)
            return prediction

        def __getattr__(self, name):
            return getattr(self.inner, name)

    rows: list = []
    records, _ = evaluate_model(
        Recording(method), batches, objects, stats, progress=False, baseline=False, bop_results=rows
    )
    found = [r["add_m"] for r in records if r["add_m"] is not None]  # NMS may drop one of two overlapping dice
    assert len(found) > len(records) / 2 and max(found) < 1e-4  # the detections are the ground truth
    out = tmp_path / "results.csv"
    write_bop_results(rows, out)
    parsed = load_bop_results(out)

    # Expected, from the shards on disk: scene_id = the global shard index, im_id = the position in the shard.
    entries = dataset_shards(dataset)
    assert [(e.split, e.index) for e in entries] == [("train", 0), ("val", 1)]
    gt_mm, ids = {}, {}
    for entry in entries:
        for position, (key, fields) in enumerate(iter_shard(entry.path)):
            gt_mm[key], ids[key] = json.loads(fields["gt.json"]), (entry.index, position)
    detections = [(key, det) for batch, dets in zip(batches, seen, strict=True)
                  for key, image_dets in zip(batch.key, dets, strict=True) for det in image_dets]  # fmt: skip
    assert len(parsed) == len(detections) == len(found)
    assert {(r["scene_id"], r["im_id"]) for r in parsed} == {ids[k] for k, _ in detections}
    assert {r["scene_id"] for r in parsed} == {0, 1}
    times: dict[tuple[int, int], float] = {}
    for res, (key, det) in zip(parsed, detections, strict=True):
        assert (res["scene_id"], res["im_id"]) == ids[key] == bop_image_ids(key)
        assert res["obj_id"] == objects.classes[det.class_index].obj_id == 1 != det.class_index
        assert res["score"] == pytest.approx(det.confidence, rel=1e-12)
        np.testing.assert_allclose(res["R"], det.R.double().numpy(), atol=1e-12)
        np.testing.assert_allclose(res["t"][:, 0], det.t.double().numpy() * 1000.0, rtol=1e-9)
        # t in mm: the same as the stored cam_t_m2c of one instance (the oracle detects the ground truth)
        dist = min(np.abs(res["t"][:, 0] - np.asarray(g["cam_t_m2c"])).max() for g in gt_mm[key])
        assert dist < 0.5, (key, res["t"], gt_mm[key])
        assert res["time"] >= 0
        assert times.setdefault((res["scene_id"], res["im_id"]), res["time"]) == res["time"]  # one time per image


@pytest.mark.slow
def test_the_eval_command_writes_the_bop_results_of_a_run(dataset, tmp_path, capsys):
    """`python -m train eval --bop-results` end to end, on a run of a single training step (cheap)."""
    from train.run.loop import train_run
    from train.run.run_folder import TrainSettings

    run = tmp_path / "run"
    settings = TrainSettings(batch_size=4, num_workers=0, val_every=0, epochs=1, eval_points=200, loss_points=100,
                             augment=False)  # fmt: skip
    train_run(TrainJob(str(dataset), run, settings=settings), progress=False, log=lambda s: None)
    out = tmp_path / "bop" / "res.csv"
    out.parent.mkdir()
    args = ["eval", "--run", str(run), "--data", str(dataset), "--no-progress", "--bop-results", str(out)]
    assert main(args) == 0
    assert f"detections -> {out}" in capsys.readouterr().out
    assert out.read_text().split("\n")[0] == "scene_id,im_id,obj_id,score,R,t,time"
    for res in load_bop_results(out):  # an untrained network: any rows are of the val shard (global index 1)
        assert res["scene_id"] == 1 and 0 <= res["im_id"] < 4 and res["obj_id"] == 1 and res["time"] >= 0


def test_the_eval_command_takes_bop_results(tmp_path, capsys):
    out = tmp_path / "res.csv"
    assert main(["eval", "--run", str(tmp_path / "nope"), "--data", str(tmp_path), "--bop-results", str(out)]) == 2
    assert "run.json: missing" in capsys.readouterr().err and not out.exists()
