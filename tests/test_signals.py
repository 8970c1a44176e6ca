"""SIGTERM (`kill`, a batch scheduler, a container stop) ends a run and every process the run started.

`synthgen render --workers 2` stops as Ctrl-C stops it: its renderer processes end with it, the
complete shards stay booked, and the same command resumes; a driver killed outright (SIGKILL) takes
its renderers with it. The trainer (`python -m train ppn`) saves its checkpoint and leaves no
DataLoader worker behind, also with --online (a renderer in each worker).

Each run starts with a marker in its environment, which every process it starts inherits, so the
processes of a run are found in /proc even after they are re-parented to init.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from sample_factory import tiny_scene_yaml
from test_pipeline import keys_in_shards, processes, wait_for_a_complete_shard

from synthgen.dataset.pipeline import run_render
from synthgen.dataset.shards import sha256_file
from synthgen.qa import check_dataset
from synthgen.scene.config import load_scene_config

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
MARK = "SYNTHGEN_TEST_RUN"
TINY = tiny_scene_yaml("tiny_signals", seed=5, images=8)
TRAIN = ("--input-size 64 --epochs 1000 --batch-size 2 --workers 2 --val-every 0 --checkpoint-every 100000 "
         "--no-progress --device cpu").split()  # fmt: skip


def marked_processes(marker: str) -> list[tuple[int, str]]:
    """(pid, command line) of every live process whose environment holds MARK=marker (zombies left out)."""
    needle = f"{MARK}={marker}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            if (entry / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError):
            continue
        found.append((int(entry.name), cmdline))
    return found


def left_behind(marker: str, grace_s: float = 10.0) -> list[tuple[int, str]]:
    """The marked processes still alive grace_s after the run's own process ended (none: [])."""
    deadline = time.time() + grace_s
    while (left := marked_processes(marker)) and time.time() < deadline:
        time.sleep(0.2)
    return left


def end_marked(marker: str) -> None:
    """SIGKILL what a failed test left of its run, so that it does not outlive the test."""
    for pid, _ in marked_processes(marker):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def wait_until(condition: Callable[[], bool], what: str, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while not condition():
        if time.time() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.2)


def children(pid: int, cmdline_has: str = "") -> list[int]:
    return [p for p, ppid, cmdline in processes() if ppid == pid and cmdline_has in cmdline]


def start(cmd: list[str], marker: str, log: Path) -> subprocess.Popen:
    """Run cmd with the marker in its environment, its output into log (a pipe would stay open in an orphan)."""
    with log.open("w") as sink:
        return subprocess.Popen(cmd, cwd=REPO, env={**os.environ, MARK: marker}, stdout=sink, stderr=subprocess.STDOUT)


def render_cmd(scene: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "synthgen.cli", "render", str(scene), "--out", str(out), "--images", "8",
            "--workers", "2"]  # fmt: skip


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "tiny_signals.yaml"
    path.write_text(TINY)
    return path


def test_sigterm_stops_the_render_and_its_renderers_keeping_the_complete_shards_and_the_same_command_resumes(
    scene, tmp_path
):
    out, log, marker = tmp_path / "data", tmp_path / "render.log", secrets.token_hex(8)
    proc = start(render_cmd(scene, out), marker, log)
    try:
        wait_for_a_complete_shard(out)
        assert len(children(proc.pid, "spawn_main")) == 2, "the two renderer processes are not running"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        left = left_behind(marker)
    finally:
        proc.kill()
        end_marked(marker)
    assert not left, f"processes of the stopped render still running: {left}"
    output = log.read_text()
    assert proc.returncode == 130, output
    assert "rerun the same command to resume" in output and "Traceback" not in output, output
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["state"] == "incomplete" and 1 <= len(manifest["shards"]) < 4
    for rel, record in manifest["shards"].items():
        assert sha256_file(out / rel) == record["sha256"], rel
    assert not list(out.rglob("*.tmp*")), "a partial shard was left"

    again = subprocess.run(render_cmd(scene, out), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "already done" in again.stdout
    keys = keys_in_shards(out)
    assert len(keys) == 8 and set(keys.values()) == {1}
    report = check_dataset(out, max_samples=2)
    assert report.ok, report.text()


def test_a_render_driver_killed_outright_takes_its_renderers_with_it(scene, tmp_path):
    out, log, marker = tmp_path / "data", tmp_path / "render.log", secrets.token_hex(8)
    proc = start(render_cmd(scene, out), marker, log)
    try:
        wait_until(lambda: len(children(proc.pid, "spawn_main")) == 2, "two renderer processes")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        left = left_behind(marker)
    finally:
        proc.kill()
        end_marked(marker)
    assert not left, f"renderers of the killed driver still running: {left}"


@pytest.fixture(scope="module")
def dataset(scene, tmp_path_factory) -> Path:
    """8 tiny Mitsuba images in 4 shards."""
    out = tmp_path_factory.mktemp("tiny_dataset")
    run_render(load_scene_config(scene), out, workers=1, progress=False)
    return out


@pytest.mark.parametrize("source", ["data", "online"])
def test_sigterm_to_the_trainer_saves_a_checkpoint_and_leaves_no_dataloader_worker(source, dataset, scene, tmp_path):
    run, log, marker = tmp_path / "run", tmp_path / "train.log", secrets.token_hex(8)
    data = ["--data", str(dataset)] if source == "data" else ["--online", str(scene), "--online-images", "8"]
    proc = start([sys.executable, "-m", "train", "ppn", *data, "--out", str(run), *TRAIN], marker, log)
    try:
        # Forked (shards) or spawned (online) DataLoader workers: the trainer's children either way. Its
        # Mitsuba variant probes (online, before the workers start) are children too, and are not counted.
        def workers() -> list[int]:
            return [pid for pid, ppid, cmdline in processes() if ppid == proc.pid and "set_variant" not in cmdline]

        wait_until(lambda: len(workers()) >= 2, "two DataLoader workers")
        time.sleep(1.0)  # into the training loop (the workers start there)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=45)
        left = left_behind(marker)
    finally:
        proc.kill()
        end_marked(marker)
    assert not left, f"processes of the stopped trainer still running: {left}"
    output = log.read_text()
    assert proc.returncode == 130, output
    assert "checkpoint saved" in output, output
    assert (run / "checkpoints" / "last.pt").exists()
