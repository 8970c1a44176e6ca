"""Faults a render run must survive (issue 14, "Faults"): killed outright, a full disk, dying renderers.

Each fault lands at an exact point of a shard through the ShardHooks that run_render hands
its renderer processes (tests/fault_hooks.py: ACTION:POINT:WHEN, see its docstring), or a file size
limit (RLIMIT_FSIZE: write() then fails with EFBIG, as it fails with ENOSPC on a full
disk). After each, the same command resumes: every sample exactly once, the manifest
books every shard with its checksum, and `synthgen check` passes.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from fault_hooks import FaultAt
from sample_factory import tiny_scene_yaml
from test_pipeline import keys_in_shards

from synthgen.dataset.shards import sha256_file
from synthgen.qa import check_dataset

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TESTS = REPO / "tests"
FAULT_MAIN = "import sys, fault_hooks; sys.exit(fault_hooks.main(sys.argv[1:]))"
TINY = tiny_scene_yaml("tiny_faults", seed=7, images=6)
SHARDS = ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "tiny_faults.yaml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """The scene's BOP models folder (half a megabyte), to put into an output folder before a size-limited run."""
    from synthgen.assets.registry import load_registry
    from synthgen.dataset.bop_io import write_models_folder

    root = tmp_path_factory.mktemp("models")
    write_models_folder(root, load_registry(), ["die"])
    return root / "models"


def render(scene: Path, out: Path, workers: int = 1, fault: str = "", max_file_bytes: int | None = None):
    """`synthgen render` in a process of its own, with `fault` (ACTION:POINT:WHEN) injected if given;
    returns the CompletedProcess (returncode -9: SIGKILLed)."""

    def limit_file_size() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # write() fails with EFBIG instead of killing the process
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    env = dict(os.environ)
    if fault:  # run_render with the fault's hooks, as `synthgen render` runs it (tests/fault_hooks.py)
        env["PYTHONPATH"] = os.pathsep.join([str(TESTS), *filter(None, [env.get("PYTHONPATH")])])
        cmd = [sys.executable, "-c", FAULT_MAIN, str(scene), str(out), str(workers), fault]
    else:
        cmd = [sys.executable, "-m", "synthgen.cli", "render", str(scene), "--out", str(out), "--workers", str(workers)]
    return subprocess.run(
        cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300, start_new_session=True,
        preexec_fn=limit_file_size if max_file_bytes else None,
    )  # fmt: skip


def booked(out: Path) -> dict:
    return json.loads((out / "dataset.json").read_text())["shards"]


def temporary_files(out: Path) -> list[Path]:
    return list(out.rglob(".*.tmp-*"))


def assert_complete_with_every_sample_once(out: Path) -> None:
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["state"] == "complete" and sorted(manifest["shards"]) == SHARDS
    for rel, record in manifest["shards"].items():
        assert sha256_file(out / rel) == record["sha256"], rel
    keys = keys_in_shards(out)
    assert len(keys) == 6 and set(keys.values()) == {1}, keys
    assert not temporary_files(out)
    report = check_dataset(out)
    assert report.ok, report.text()


@pytest.mark.parametrize(
    "fault",
    [
        "kill:render:3",  # in shard 1's render: its temporary file holds sample 0
        "kill:write:2",  # shard 1's samples written, the tar not finished, fsynced or renamed
        "kill:rename:2",  # shard 1 renamed into place, not yet booked in the manifest
    ],
)
def test_a_run_killed_outright_resumes_with_every_sample_exactly_once(fault, scene, tmp_path):
    out = tmp_path / "data"
    killed = render(scene, out, fault=fault)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert "shard-000001.tar" not in booked(out) and "shard-000002.tar" not in booked(out)
    unbooked = out / "shard-000001.tar"
    if fault.startswith("kill:rename"):
        assert unbooked.exists() and not temporary_files(out)
        before = sha256_file(unbooked)
    else:
        assert not unbooked.exists() and temporary_files(out), "the kill did not land inside shard 1"
    # The killed run's lock file stays behind; the kernel released its flock, so it does not block.
    assert (out / ".synthgen.lock").read_text().startswith("pid ")

    resumed = render(scene, out)
    assert resumed.returncode == 0, resumed.stderr
    if fault.startswith("kill:rename"):  # read back whole and booked, not rendered again
        assert "1 found whole on disk and booked" in resumed.stdout, resumed.stdout
        assert sha256_file(unbooked) == before
    assert_complete_with_every_sample_once(out)


def test_a_renamed_but_unbooked_shard_that_does_not_read_back_is_rendered_again(scene, tmp_path):
    out = tmp_path / "data"
    assert render(scene, out, fault="kill:rename:2").returncode == -signal.SIGKILL
    unbooked = out / "shard-000001.tar"
    with unbooked.open("r+b") as fh:  # damaged after the rename (a disk error): it must not be trusted
        fh.truncate(unbooked.stat().st_size // 2)

    resumed = render(scene, out)
    assert resumed.returncode == 0, resumed.stderr
    assert "found whole on disk" not in resumed.stdout and "4 images in 2 shards (1 already done)" in resumed.stdout
    assert_complete_with_every_sample_once(out)


def test_a_full_disk_while_writing_a_shard_stops_with_a_clear_message_and_the_run_resumes(scene, models, tmp_path):
    out = tmp_path / "data"
    out.mkdir()
    shutil.copytree(models, out / "models")  # larger than the limit; a shard (40 KB) is too
    full = render(scene, out, max_file_bytes=20_000)
    assert full.returncode == 1, full.stderr
    assert "Traceback" not in full.stderr, full.stderr
    message = full.stderr.strip().splitlines()[-1]
    assert message.startswith(f"synthgen: error: disk full writing {out / 'shard-000000.tar'}: "), message
    assert "bytes free" in message and message.endswith("free space and rerun the same command to resume")
    assert not temporary_files(out) and not list(out.glob("shard-*.tar")), "a partial shard was left"
    manifest = json.loads((out / "dataset.json").read_text())  # whole, and books nothing
    assert manifest["shards"] == {} and manifest["state"] == "incomplete"

    resumed = render(scene, out)
    assert resumed.returncode == 0, resumed.stderr
    assert_complete_with_every_sample_once(out)


def test_a_full_disk_while_writing_the_manifest_keeps_the_old_one_whole(scene, tmp_path):
    out = tmp_path / "data"
    assert render(scene, out).returncode == 0
    before = (out / "dataset.json").read_bytes()
    full = render(scene, out, max_file_bytes=1000)  # the manifest is about 4 KB: its rewrite fails
    assert full.returncode == 1 and "Traceback" not in full.stderr, full.stderr
    assert f"disk full writing {out / 'dataset.json'}: " in full.stderr, full.stderr
    assert (out / "dataset.json").read_bytes() == before and not temporary_files(out)

    again = render(scene, out)
    assert again.returncode == 0 and "(3 already done)" in again.stdout, again.stderr
    assert_complete_with_every_sample_once(out)


def test_a_renderer_that_exits_mid_shard_is_replaced_and_its_shard_retried(scene, tmp_path):
    out = tmp_path / "data"
    # The first renderer exits at its 5th sample (shard 2, sample 0); its replacement renders 2.
    result = render(scene, out, fault="exit:render:5")
    assert result.returncode == 0, result.stderr
    assert "1 retries" in result.stdout, result.stdout
    assert_complete_with_every_sample_once(out)


def test_a_shard_whose_renderer_dies_three_times_is_named_and_the_other_shards_complete(scene, tmp_path):
    out = tmp_path / "data"
    # Every renderer process that reaches shard 1 is SIGKILLed; two renderers, so other shards are in
    # flight when it dies, and must not be blamed for it.
    failed = render(scene, out, workers=2, fault="die:render:s1")
    assert failed.returncode == 1 and "Traceback" not in failed.stderr, failed.stderr
    message = failed.stderr.strip().splitlines()[-1]
    assert message.startswith("synthgen: error: 1 shard(s) failed after 3 tries: shard-000001.tar: "), message
    assert "its renderer process died (killed by SIGKILL) while writing it" in message
    assert "rerun the same command to retry these" in message
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["state"] == "incomplete"
    assert sorted(manifest["shards"]) == ["shard-000000.tar", "shard-000002.tar"]
    assert not temporary_files(out) and not (out / "shard-000001.tar").exists()


def test_a_malformed_fault_is_refused_naming_the_expected_form():
    with pytest.raises(ValueError, match=r"fault kill:somewhere .*expected ACTION:POINT:WHEN"):
        FaultAt.parse("kill:somewhere:2")
    assert FaultAt.parse("die:render:s1") == FaultAt("die", "render", shard=1)
