"""The two-stage PPN's evaluation diagnostics (train.ppn.two_stage_diagnostics; written by
train.run.evaluate_run.write_diagnostics).

On the two-class square images of tests/test_two_stage.py: which instances count, the dict's shape,
and with an oracle crop network (logits peaked at the true anchor and class, the exact residual)
that the gt crops' rotation is exact, that each crop kind's class is its own, that the rotation is
read from the TRUE class's logits, and that the residual and stage 1's depth are what they claim.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from tests.test_train_run_folder import TOY, ToyMethod, dataset  # noqa: F401 (dataset: the fixture)
from tests.test_two_stage import K, N, _method, _square_batch
from train.data.batch import Batch
from train.geometry.symmetry import geodesic_deg
from train.ppn.crop_rotation import ray_rotation
from train.ppn.crop_spec import CropSpec
from train.ppn.objectness import decode_grid
from train.ppn.two_stage_diagnostics import crop_diagnostics, plot_depth, summary_lines
from train.registry import METHODS
from train.run.evaluate_run import evaluate_run, write_diagnostics
from train.run.jobs import EvalJob, TrainJob
from train.run.loop import train_run
from train.run.run_folder import TrainSettings

F = 100.0  # K's focal length, pixels


def _batches() -> list[Batch]:
    first = _square_batch(3, images=4)
    first.visib_fract[0, 0] = 0.1  # below min_crop_visib (0.3): left out
    first.visib_fract[1, 0] = float("nan")  # unknown: counts as visible
    return [first, _square_batch(4, images=2)]


def _uv(t: torch.Tensor) -> torch.Tensor:
    uvw = t @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def test_which_instances_count_and_the_dicts_shape():
    method = _method()
    method.model.eval()
    batches = _batches()
    diag = crop_diagnostics(method, batches, max_images=5)  # the second batch's second image is not read
    assert diag["images"] == 5 and diag["n"] == 4
    assert diag["excluded"] == {"below_min_visib": 1, "no_centre_cell": 0}
    # classes alternate by row (box0, box1, ...): box0 at rows 0 (hidden), 2 and the second batch's 0
    assert {k: v["n"] for k, v in diag["per_class"].items()} == {"box0": 2, "box1": 2}
    pooled = diag["pooled"]
    assert pooled["n"] == 4
    for crop in ("gt_crop", "stage1_crop"):
        for key in ("rotation", "rotation_sym"):
            r = pooled[crop][key]
            assert set(r) == {"median_deg", "within_15_pct", "within_30_pct", "within_45_pct"}
            assert 0 <= r["median_deg"] <= 180 and r["within_15_pct"] <= r["within_30_pct"] <= r["within_45_pct"]
        assert pooled[crop]["rotation_sym"]["median_deg"] <= pooled[crop]["rotation"]["median_deg"] + 1e-9
        assert 0 <= pooled[crop]["class_accuracy_pct"] <= 100
    for key in ("stage1", "residual"):
        assert set(pooled["depth"][key]) == {"median_abs_mm", "median_rel_pct"}
    true_mm = [1000 * float(batches[0].t[b, 0, 2]) for b in (1, 2, 3)] + [1000 * float(batches[1].t[0, 0, 2])]
    assert [t for t, _ in diag["depth_pairs_mm"]] == pytest.approx(true_mm, abs=1e-3)
    json.dumps(diag, allow_nan=False)  # JSON as written: no NaN
    everything = crop_diagnostics(method, batches)
    assert everything["images"] == 6 and everything["n"] == 5
    lines = summary_lines(diag)
    assert len(lines) == 3 and "4 instances >= 30% visible" in lines[0]


def test_an_oracle_crop_net_gives_exact_gt_crop_rotations_and_depths(monkeypatch):
    torch.manual_seed(0)
    method = _method()
    method.model.eval()
    net = method._crop_net
    anchors = net.anchors  # (64, 3, 3)
    batches = _batches()
    calls = []  # per call: (true classes (n,), anchors (n,), residuals (n, 3)), in crop_diagnostics's order
    expected_rot, expected_s1_z, true_z = [], [], []
    i = 0
    for batch in batches:
        rows = [b for b in range(len(batch.key)) if not batch.visib_fract[b, 0] < 0.3]
        t = batch.t[rows, 0]
        uv = _uv(t)
        n = len(rows)
        k = torch.tensor([(7 * (i + j) + 3) % len(anchors) for j in range(n)])
        i += n
        # each true rotation IS an anchor as seen along its centre's ray (R_ego = R_ray R_allo)
        R = ray_rotation(K.double().expand(n, 3, 3), uv.double()).float() @ anchors[k]
        batch.R[rows, 0] = R
        classes = batch.obj_ids[rows, 0] - 1
        size = F * method._diameters[classes] / t[:, 2]
        # stage 1, untrained, at each instance's centre cell
        with torch.no_grad():
            grid = decode_grid(method.model(method._layout(batch.image))["grid"].float(), N)
        g = ((uv + 0.5) / (N / grid.score.shape[-1])).floor().long()
        rows_t = torch.tensor(rows)
        at = (rows_t, g[:, 1], g[:, 0])
        s1 = CropSpec(rows_t, K.expand(n, 3, 3), grid.centre[at], grid.size[at])
        calls.append((classes, k, torch.zeros(n, 3)))  # gt crops: no residual needed
        calls.append((classes, k, s1.residual_targets(uv, size)))
        R_s1 = ray_rotation(s1.K.double(), s1.uv.double()).float() @ anchors[k]
        expected_rot += np.atleast_1d(geodesic_deg(R_s1.double().numpy(), R.double().numpy())).tolist()
        expected_s1_z += (F * method._diameters[classes] / s1.size).tolist()
        true_z += t[:, 2].tolist()

    def oracle(crops: torch.Tensor) -> dict[str, torch.Tensor]:
        classes, k, residual = calls[len(seen)]
        seen.append(len(crops))
        n = len(crops)
        assert n == len(classes)
        gt_crops = len(seen) % 2 == 1
        rot = torch.zeros(n, 2, len(anchors))
        far = geodesic_deg(anchors[k].double().numpy()[:, None], anchors.double().numpy()[None]).argmax(axis=1)
        rot[torch.arange(n), 1 - classes, torch.from_numpy(far)] = 30.0  # the other class's row: the opposite
        rot[torch.arange(n), classes, k] = 30.0
        # the class: right on gt crops, wrong on stage-1 crops (the two accuracies are the crops' own)
        shown = classes if gt_crops else 1 - classes
        return {"class_logits": 10.0 * torch.nn.functional.one_hot(shown, 2).float(), "rot_logits": rot,
                "residual": residual}  # fmt: skip

    seen: list[int] = []
    monkeypatch.setattr(net, "outputs", oracle)
    diag = crop_diagnostics(method, batches)
    assert seen == [3, 3, 2, 2]
    pooled = diag["pooled"]
    assert pooled["n"] == 5
    assert pooled["gt_crop"]["rotation"]["median_deg"] < 0.5
    assert pooled["gt_crop"]["rotation"]["within_15_pct"] == 100.0
    assert pooled["gt_crop"]["rotation_sym"]["median_deg"] < 0.5
    assert pooled["gt_crop"]["class_accuracy_pct"] == 100.0
    assert pooled["stage1_crop"]["class_accuracy_pct"] == 0.0
    for name in ("box0", "box1"):
        assert diag["per_class"][name]["gt_crop"]["class_accuracy_pct"] == 100.0
    # on the stage-1 crops the TRUE class's anchor, seen along the stage-1 centre's ray
    assert pooled["stage1_crop"]["rotation"]["median_deg"] == pytest.approx(np.median(expected_rot), abs=0.05)
    assert pooled["stage1_crop"]["rotation"]["median_deg"] < 90  # not the other class's opposite anchor
    # the exact residual puts the depth on the truth; stage 1's own is f d / s of its size
    assert pooled["depth"]["residual"]["median_abs_mm"] < 0.05
    pred = np.array([p for _, p in diag["depth_pairs_mm"]])
    assert pred == pytest.approx(1000 * np.array(true_z), abs=0.05)
    s1_err = 1000 * np.median(np.abs(np.array(expected_s1_z) - np.array(true_z)))
    assert s1_err > 1.0  # untrained stage 1: far from the truth
    assert pooled["depth"]["stage1"]["median_abs_mm"] == pytest.approx(s1_err, rel=1e-3)
    rel = 100 * np.median(np.abs(np.array(expected_s1_z) - np.array(true_z)) / np.array(true_z))
    assert pooled["depth"]["stage1"]["median_rel_pct"] == pytest.approx(rel, rel=1e-3)


def test_plot_depth_writes_a_png_of_the_requested_size(tmp_path):
    pairs = [[150.0, 160.0], [200.0, 190.0], [250.0, 2500.0], [180.0, math.inf]]  # a wild and a non-finite one
    path = plot_depth(pairs, tmp_path / "depth.png", size=(300, 240))
    with Image.open(path) as img:
        assert img.format == "PNG" and img.size == (300, 240)
        colours = {c for _, c in img.convert("RGB").getcolors(300 * 240)}
    assert (31, 119, 180) in colours  # the points
    with Image.open(plot_depth([], tmp_path / "empty.png", size=(200, 100))) as img:
        assert img.size == (200, 100)


def test_write_diagnostics_writes_json_and_the_depth_plot(tmp_path):
    method = _method()
    method.model.eval()
    diag = method.diagnostics(_batches(), 5)
    lines = write_diagnostics(diag, tmp_path)
    assert json.loads((tmp_path / "diagnostics.json").read_text())["n"] == 4
    assert (tmp_path / "depth.png").exists() and len(lines) == 4
    other = tmp_path / "other"
    other.mkdir()
    assert write_diagnostics({"anything": 1}, other) == [f"diagnostics -> {other / 'diagnostics.json'}"]
    assert not (other / "depth.png").exists()


def test_evaluate_run_writes_the_diagnostics_of_a_method_that_has_them(dataset, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setitem(METHODS, "toy", TOY)
    settings = TrainSettings(batch_size=4, num_workers=0, epochs=1, log_every=1, checkpoint_every=1000,
                             max_val_images=None, eval_points=200, augment=False, shuffle_buffer=0)  # fmt: skip
    run = tmp_path / "run"
    train_run(TrainJob(str(dataset), run, settings=settings, method="toy"), progress=False, log=lambda s: None)
    result = evaluate_run(run, EvalJob(str(dataset), max_images=5), progress=False, log=lambda s: None)
    assert "diagnostics" not in result and not (run / "eval" / "diagnostics.json").exists()  # none: unaffected
    asked = []

    def diagnostics(self, loader, max_images):
        asked.append((sum(len(b.key) for b in loader), max_images))  # a fresh pass over the same data
        return {"images": min(asked[-1]), "n": 0}

    monkeypatch.setattr(ToyMethod, "diagnostics", diagnostics, raising=False)
    logged: list[str] = []
    result = evaluate_run(run, EvalJob(str(dataset), max_images=5), progress=False, log=logged.append)
    assert asked and asked[0][0] >= 5 and asked[0][1] == 5
    assert result["diagnostics"] == {"images": 5, "n": 0}
    assert json.loads((run / "eval" / "diagnostics.json").read_text()) == {"images": 5, "n": 0}
    assert logged[-1] == f"diagnostics -> {run / 'eval' / 'diagnostics.json'}"
