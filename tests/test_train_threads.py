"""CPU threads of training: loader workers run single-threaded, --threads and OMP_WAIT_POLICY reach torch.

Thread counts and environment only; no timing decides a test here.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_train_data import write_dataset

from train.__main__ import _parser
from train.data.batch import TensorSample
from train.data.streams import StreamOptions, make_loader
from train.run.loop import StepTimes
from train.run.threads import WAIT_POLICY_ENV, apply_threads, available_cores, default_threads

REPO = Path(__file__).resolve().parents[1]


def record_threads(sample: TensorSample, rng) -> TensorSample:
    """A sample hook: the worker's cv2 and torch thread counts, as an extra field of the sample."""
    threads = torch.tensor([cv2.getNumThreads(), torch.get_num_threads()])
    return dataclasses.replace(sample, extras={**sample.extras, "threads": threads})


def test_a_loader_worker_runs_cv2_and_torch_on_one_thread(tmp_path):
    write_dataset(tmp_path / "data")
    image = np.random.default_rng(0).random((1500, 2000), dtype=np.float32)
    for _ in range(5):  # cv2's thread pool running in the parent: a forked worker must not hang on it
        cv2.resize(image, (1000, 750))
    before = cv2.getNumThreads(), torch.get_num_threads()
    loader = make_loader(str(tmp_path / "data"), batch_size=2, num_workers=1,
                         options=StreamOptions(sample_hook=record_threads))  # fmt: skip
    threads = next(iter(loader)).extras["threads"]
    assert threads.tolist() == [[1, 1], [1, 1]]
    assert torch.get_num_threads() == before[1]  # the trainer's torch threads are left alone


def test_the_default_threads_leave_a_core_per_rendering_worker():
    cores = available_cores()
    assert default_threads(1, renders=False) == cores
    assert default_threads(1, renders=True) == max(1, cores - 1)
    assert default_threads(cores + 3, renders=True) == 1


def test_apply_threads_sets_torch_threads_and_refuses_zero():
    before = torch.get_num_threads()
    try:
        assert apply_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="at least 1"):
        apply_threads(0)


def test_threads_flag_takes_a_positive_count_and_defaults_to_none():
    args = _parser().parse_args(["ppn", "--data", "d", "--out", "o", "--threads", "2"])
    assert args.threads == 2
    assert _parser().parse_args(["ppn", "--data", "d", "--out", "o"]).threads is None
    with pytest.raises(SystemExit):
        _parser().parse_args(["ppn", "--data", "d", "--out", "o", "--threads", "0"])


def test_the_cli_runs_without_omp_wait_policy_set_and_shows_threads():
    env = {k: v for k, v in os.environ.items() if k != WAIT_POLICY_ENV}
    env["PYTHONPATH"] = str(REPO)
    done = subprocess.run([sys.executable, "-m", "train", "ppn", "--help"], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "--threads N" in done.stdout and "OMP_WAIT_POLICY" in done.stdout


def test_passive_waiting_reaches_the_re_executed_process(tmp_path):
    probe = tmp_path / "probe"
    probe.mkdir()
    (probe / "__main__.py").write_text(
        "import os, sys\n"
        "from train.run.threads import reexec_with_passive_wait\n"
        "print('start', os.environ.get('OMP_WAIT_POLICY'), sys.argv[1:])\n"
        "reexec_with_passive_wait('probe')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != WAIT_POLICY_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(tmp_path)])
    done = subprocess.run([sys.executable, "-m", "probe", "x"], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["start None ['x']", "start PASSIVE ['x']"]


def test_step_times_leave_out_the_first_step_and_split_off_the_wait():
    times = StepTimes()
    assert times.summary() is None
    for _ in range(3):
        times.resume()
        times.step_done(times._mark + 0.0)  # the batch was there at once
    summary = times.summary()
    assert summary["steps"] == 2 and 0.0 <= summary["data_wait_share"] < 1e-3
    assert summary["seconds_per_step_median"] >= 0.0
