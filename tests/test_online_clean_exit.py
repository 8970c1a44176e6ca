"""An online training run (`python -m train ppn --online`) ends with nothing on stderr, also when Ctrl-C stops it.

The renderers live in the DataLoader workers (spawned processes, one renderer each), which share
the trainer's stderr. What showed there: nanobind's leak report for the sampler's manifold3d
meshes, still held when a worker's interpreter exited; "terminate called without an active
exception" from a worker stopped just as it finished a batch (its queue's feeder thread still
sharing the tensors, in torch's C++, when the interpreter finalized); and, when Ctrl-C (SIGINT to
the terminal's whole process group) reached the workers, "terminate called after throwing ..."
from a C++ module interrupted in its initialisation, worker tracebacks, and Mitsuba cancelling a
render. So the runs here are real trainers in a subprocess with their own process group,
interrupted as a terminal interrupts them: os.killpg(SIGINT); the feeder race, which needs a
batch in flight at the moment a worker stops, is also made certain in a worker of its own.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sample_factory import tiny_scene_yaml
from test_signals import MARK, children, end_marked, left_behind, wait_until

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TINY = tiny_scene_yaml("tiny_clean_exit", seed=11, images=4)
TRAIN = ("--input-size 64 --batch-size 2 --workers 2 --val-every 0 --checkpoint-every 100000 --no-progress "
         "--device cpu").split()  # fmt: skip
RENDERERS = ["mitsuba", "blender"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "tiny_clean_exit.yaml"
    path.write_text(TINY)
    return path


def _as_from_a_terminal() -> None:
    """In the child before exec: SIGINT handled as in a shell's foreground job, whatever the test runner set."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def start_trainer(scene: Path, renderer: str, run: Path, epochs: int, tmp: Path, marker: str) -> subprocess.Popen:
    """The online trainer in its own session (a process group, as a terminal's job), stdout and stderr in files."""
    cmd = [sys.executable, "-m", "train", "ppn", "--online", str(scene), "--online-renderer", renderer,
           "--online-images", "4", "--epochs", str(epochs), "--out", str(run), *TRAIN]  # fmt: skip
    with (tmp / "stdout.txt").open("w") as out, (tmp / "stderr.txt").open("w") as err:
        return subprocess.Popen(
            cmd, cwd=REPO, env={**os.environ, MARK: marker}, stdout=out, stderr=err,
            start_new_session=True, preexec_fn=_as_from_a_terminal,
        )  # fmt: skip


def stderr_lines(tmp: Path) -> list[str]:
    """What the run and its workers wrote to stderr, one non-blank line each (an online run writes none)."""
    return [line for line in (tmp / "stderr.txt").read_text().splitlines() if line.strip()]


@pytest.mark.parametrize("renderer", RENDERERS)
def test_an_online_run_that_ends_writes_nothing_to_stderr(renderer, scene, tmp_path):
    marker = secrets.token_hex(8)
    proc = start_trainer(scene, renderer, tmp_path / "run", 2, tmp_path, marker)
    try:
        proc.wait(timeout=300)
        left = left_behind(marker)
    finally:
        proc.kill()
        end_marked(marker)
    assert proc.returncode == 0, (tmp_path / "stdout.txt").read_text() + "\n".join(stderr_lines(tmp_path))
    assert stderr_lines(tmp_path) == [], "\n".join(stderr_lines(tmp_path))
    assert not left, f"processes of the finished run still running: {left}"


def _maps(pid: int, library: str) -> bool:
    try:
        return library in Path(f"/proc/{pid}/maps").read_text()
    except OSError:  # gone
        return False


def _workers_starting(proc: subprocess.Popen, run: Path) -> None:
    """Once a worker has loaded torch's C++ library: it is importing torch (a second or more), not yet serving."""
    wait_until(
        lambda: any(_maps(pid, "libtorch_cpu") for pid in children(proc.pid, "spawn_main")), "a worker importing torch"
    )


def _workers_rendering(proc: subprocess.Popen, run: Path) -> None:
    log = run / "log.csv"
    wait_until(lambda: log.exists() and "\ntrain," in log.read_text(), "the first log row (step 10)", timeout=240)


@pytest.mark.parametrize("renderer", RENDERERS)
@pytest.mark.parametrize("when", [_workers_starting, _workers_rendering], ids=["workers_starting", "workers_rendering"])
def test_ctrl_c_stops_an_online_run_with_a_checkpoint_and_nothing_on_stderr(renderer, when, scene, tmp_path):
    run, marker = tmp_path / "run", secrets.token_hex(8)
    proc = start_trainer(scene, renderer, run, 1000, tmp_path, marker)
    try:
        when(proc, run)
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the trainer and its workers all get it
        proc.wait(timeout=120)
        left = left_behind(marker)
    finally:
        proc.kill()
        end_marked(marker)
    stdout = (tmp_path / "stdout.txt").read_text()
    assert proc.returncode == 130, stdout + "\n".join(stderr_lines(tmp_path))
    assert stderr_lines(tmp_path) == [], "\n".join(stderr_lines(tmp_path))
    assert "checkpoint saved, run the same command to resume" in stdout, stdout
    assert "Received interrupt signal" not in stdout, "Mitsuba cancelled a render in a worker:\n" + stdout
    assert (run / "checkpoints" / "last.pt").exists()
    assert not left, f"processes of the interrupted run still running: {left}"


def put_a_batch_and_stop() -> None:
    """What a DataLoader worker does as it stops: put a batch (its tensors are shared through file
    descriptors by the queue's feeder thread, in torch's C++), cancel_join_thread(), close(), return."""
    import multiprocessing

    import torch
    import torch.multiprocessing  # torch's tensor reductions for the queue's pickler

    queue = multiprocessing.get_context("spawn").Queue()
    queue.put({"image": torch.ones(64, 1024, 1024)})  # 256 MiB: copying it to shared memory takes a while
    time.sleep(0.05)  # the feeder thread takes the GIL, pickles, and is copying (GIL released) when we return
    queue.cancel_join_thread()
    queue.close()


def test_an_online_worker_that_stops_while_its_last_batch_is_sent_exits_cleanly():
    code = (
        "from train.data.streams import _RendererContext\n"
        "from test_online_clean_exit import put_a_batch_and_stop\n"
        "worker = _RendererContext().Process(target=put_a_batch_and_stop)\n"
        "worker.start()\n"
        "worker.join()\n"
        "print(worker.exitcode)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])}
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["0"], f"the worker exited with {done.stdout.strip()}:\n{done.stderr}"
    assert done.stderr == "", done.stderr
