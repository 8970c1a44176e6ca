"""`python -m train predict`: a run on a user's own images gives the poses `eval` gives for the same images.

A tiny PPN trained for one step (its detection threshold set to 0 in run.json, so every image
has detections to compare), a folder of the val split's rendered images written as PNGs with
their camera.json; predict's poses against method.predict on the evaluation loader's batches.
"""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
import test_marn_training

from synthgen.dataset.manifest import dataset_shards
from synthgen.dataset.shards import decode_sample, iter_shard
from train.__main__ import main
from train.data.streams import make_loader
from train.run.jobs import TrainJob
from train.run.loop import train_run
from train.run.predict import read_camera
from train.run.run_folder import RunError, TrainSettings, load_run

dataset = test_marn_training.dataset  # 8 Mitsuba-rendered smoke images, train and val


@pytest.fixture(scope="module")
def ppn_run(dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("ppn_run") / "run"
    settings = TrainSettings(batch_size=2, epochs=1, num_workers=0, augment=False, eval_points=500, loss_points=100)
    train_run(TrainJob(str(dataset), run, settings=settings), progress=False, stop_after_steps=1, log=lambda s: None)
    meta = json.loads((run / "run.json").read_text())
    meta["settings"]["conf_threshold"] = 0.0  # an untrained PPN: keep every cell's best after NMS
    (run / "run.json").write_text(json.dumps(meta))
    return run


def _write_images(dataset, folder):
    folder.mkdir()
    K = None
    for entry in dataset_shards(dataset, "val"):
        for key, members in iter_shard(entry.path):
            decoded = decode_sample(members, key=key)
            cv2.imwrite(str(folder / f"{key}.png"), cv2.cvtColor(decoded.image, cv2.COLOR_RGB2BGR))
            K = np.asarray(decoded.K, np.float64)
            h, w = decoded.image.shape[:2]
    camera = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": w, "height": h, "depth_scale": 1.0}
    (folder.parent / "camera.json").write_text(json.dumps(camera))
    return folder.parent / "camera.json"


@pytest.mark.slow
def test_predict_on_a_folder_of_rendered_images_gives_evals_poses(dataset, ppn_run, tmp_path):
    camera = _write_images(dataset, tmp_path / "images")
    out = tmp_path / "out"
    assert main(["predict", "--run", str(ppn_run), "--camera", str(camera), str(tmp_path / "images"),
                 "--out", str(out)]) == 0  # fmt: skip
    method = load_run(ppn_run, "cpu").method
    # one image a batch, as predict runs: an untrained PPN's 40-odd near-tied detections per image would
    # otherwise reorder on the last bits a batched convolution changes
    loader = make_loader(dataset, batch_size=1, num_workers=0, split="val", shuffle_shards=False, input_size=320)
    compared = 0
    for batch in loader:
        prediction = method.predict(batch.image, batch.K)
        for key, dets in zip(batch.key, prediction.detections, strict=True):
            predicted = json.loads((out / "poses" / f"{key}.json").read_text())
            assert len(predicted) == len(dets) > 0
            for p, d in zip(predicted, dets, strict=True):
                assert p["obj_id"] == 1 and p["score"] == pytest.approx(d.confidence, abs=1e-6)
                assert np.allclose(p["R"], d.R.double().numpy(), atol=1e-5)
                assert np.allclose(np.asarray(p["t_mm"]) / 1000, d.t.double().numpy(), atol=1e-6)
                compared += 1
            assert (out / "overlays" / f"{key}.png").exists()
    rows = list(csv.DictReader((out / "results.csv").read_text().splitlines()))
    assert len(rows) == compared and {r["scene_id"] for r in rows} == {"0"}
    assert len(rows[0]["t"].split()) == 3 and float(rows[0]["time"]) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["detections"] == compared and summary["fps_ppn"] > 0


def test_bad_camera_files_and_inputs_are_errors_naming_them(tmp_path, ppn_run):
    bad = tmp_path / "camera.json"
    bad.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320}))
    with pytest.raises(RunError, match=r"camera.json: field 'cy' missing or malformed; expected BOP camera.json"):
        read_camera(bad)
    assert read_camera_k({"cam_K": [500, 0, 320, 0, 510, 240, 0, 0, 1], "width": 640, "height": 480}, tmp_path)[1] == (
        640, 480,
    )  # fmt: skip
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 79.5, "cy": 59.5, "width": 640, "height": 480}))
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.zeros((120, 160, 3), np.uint8))
    from train.run.predict import predict

    with pytest.raises(RunError, match=r"frame a is 160x120, the camera .* says 640x480"):
        predict(ppn_run, tmp_path / "img", good, tmp_path / "out")
    with pytest.raises(RunError, match="no such file or folder"):
        predict(ppn_run, tmp_path / "missing.png.d", good, tmp_path / "out")
    with pytest.raises(RunError, match="give --marn MARN_RUN and --refine K"):
        predict(ppn_run, tmp_path / "img", good, tmp_path / "out", refine=2)


def read_camera_k(cam: dict, folder) -> tuple:
    path = folder / "cam_k.json"
    path.write_text(json.dumps(cam))
    K, size = read_camera(path)
    assert K[1, 1] == 510 and K[0, 2] == 320
    return K, size


def test_a_video_is_read_frame_by_frame(tmp_path):
    from train.run.predict import iter_frames

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
    for i in range(3):
        writer.write(np.full((48, 64, 3), 60 * i, np.uint8))
    writer.release()
    frames = list(iter_frames(path))
    assert [name for name, _ in frames] == ["clip_000000", "clip_000001", "clip_000002"]
    assert frames[2][1].shape == (48, 64, 3) and abs(int(frames[2][1].mean()) - 120) < 10
