from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest

from synthgen.core.folder_lock import FolderLock
from synthgen.dataset.pipeline import plan_shards, run_render
from synthgen.scene.config import load_scene_config

pytestmark = pytest.mark.slow

SMOKE = Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml"


def smoke_config(images=8, shard_size=4, renderer="mitsuba", splits=()):
    cfg = load_scene_config(SMOKE)
    return replace(
        cfg,
        output=replace(cfg.output, images=images, shard_size=shard_size, splits=splits),
        render=replace(cfg.render, renderer=renderer),
    )


def processes() -> list[tuple[int, int, str]]:
    """(pid, parent pid, command line) of every process, from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        out.append((int(entry.name), ppid, cmdline))
    return out


def wait_for_a_complete_shard(out: Path, timeout: float = 240) -> None:
    """Block until the manifest of a running render books its first shard."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        manifest = out / "dataset.json"
        if manifest.exists() and len(json.loads(manifest.read_text())["shards"]) >= 1:
            return
        time.sleep(0.2)
    raise AssertionError(f"no shard completed in {out} within {timeout} s")


def keys_in_shards(folder: Path) -> Counter:
    """How often each sample key occurs across the folder's shards (plain tarfile)."""
    keys: Counter = Counter()
    for shard in sorted(folder.glob("shard-*.tar")):
        with tarfile.open(shard) as tar:
            keys.update(m.name.split(".", 1)[0] for m in tar.getmembers() if m.name.endswith(".gt.json"))
    return keys


def members_by_key(folder: Path) -> dict[str, dict[str, bytes]]:
    out: dict[str, dict[str, bytes]] = {}
    for shard in sorted(folder.glob("shard-*.tar")):
        with tarfile.open(shard) as tar:
            for m in tar.getmembers():
                key, ext = m.name.split(".", 1)
                out.setdefault(key, {})[ext] = tar.extractfile(m).read()
    return out


def _worker_state() -> tuple[str, bool, list[str]]:
    """In a renderer process: its renderer's variant, whether it has a sampler, the variants it probed itself."""
    from synthgen.dataset import shard_task
    from synthgen.render import mitsuba_variants

    maker = shard_task._worker.maker
    return maker.renderer.variant, maker.sampler is not None, sorted(mitsuba_variants._probes)


def test_a_mitsuba_pool_starts_before_the_probes_settle_and_takes_their_verdicts(monkeypatch):
    """The renderer processes start while the driver's variant probes still run; each waits
    for the verdicts (send_verdicts) and builds its renderer with them, probing nothing itself."""
    import synthgen.render.mitsuba_variants as variants
    from synthgen.dataset.render_pool import send_verdicts, start_pool
    from synthgen.dataset.shard_task import RenderJob

    monkeypatch.setattr(variants, "_probes", {})
    variants.start_variant_probes()
    if variants.probes_settled():
        pytest.skip("this Mitsuba build has no JIT variant to probe")
    job = RenderJob(smoke_config(), Path("unused"))
    pool, waiting = start_pool(job, 1)
    try:
        assert waiting is not None  # unsettled probes: the workers wait on the queue
        state = pool.submit(_worker_state)
        # Verdicts the worker cannot have found itself (every JIT variant fails), sent after it started:
        # its renderer must be scalar, and it must have probed nothing.
        failed = tuple(variants.VariantVerdict(v, False, "marked") for v in variants.AUTO_VARIANTS[:2])
        send_verdicts(waiting, variants.VariantVerdicts(failed), 1)
        variant, has_sampler, probed = state.result(timeout=240)
    finally:
        pool.shutdown()
    assert variant == "scalar_rgb" and has_sampler and probed == []
    variants.settle_variant_probes()
    settled_pool, none = start_pool(job, 1)  # verdicts settled: given to the workers, no queue
    settled_pool.shutdown()
    assert none is None


def test_plan_assigns_whole_shards_to_splits():
    tasks = plan_shards(10, 3, (("train", 0.5), ("val", 0.5)))
    assert [t.samples for t in tasks] == [3, 3, 3, 1]
    assert [t.split for t in tasks] == ["train", "train", "val", "val"]
    assert [t.name for t in tasks] == ["shard-000000.tar", "shard-000001.tar"] * 2
    assert [t.shard for t in tasks] == [0, 1, 2, 3]


def test_two_workers_write_the_expected_shards(tmp_path):
    summary = run_render(smoke_config(), tmp_path, workers=2, progress=False)
    assert summary.images == 8 and summary.shards == 2
    manifest = json.loads((tmp_path / "dataset.json").read_text())
    assert manifest["state"] == "complete" and len(manifest["shards"]) == 2
    key_to_shard = json.loads((tmp_path / "key_to_shard.json").read_text())
    assert len(key_to_shard) == 8 and set(key_to_shard.values()) == {0, 1}
    samples = members_by_key(tmp_path)
    assert set(samples) == set(key_to_shard)
    for members in samples.values():
        assert {"rgb.png", "depth.png", "camera.json", "gt.json", "gt_info.json", "mask.json", "mask_visib.json",
                "synthgen.json"} <= set(members)  # fmt: skip
    assert (tmp_path / "models" / "models_info.json").exists()
    assert not list(tmp_path.rglob("*.tmp*"))


def test_annotations_do_not_depend_on_the_worker_count(tmp_path):
    run_render(smoke_config(), tmp_path / "one", workers=1, progress=False)
    run_render(smoke_config(), tmp_path / "two", workers=2, progress=False)
    one, two = members_by_key(tmp_path / "one"), members_by_key(tmp_path / "two")
    assert set(one) == set(two)
    for key in one:
        for ext in ("gt.json", "gt_info.json", "mask.json", "mask_visib.json", "camera.json"):
            assert one[key][ext] == two[key][ext], (key, ext)


def test_killed_render_resumes_without_duplicate_samples(tmp_path):
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "synthgen.cli", "render", str(SMOKE), "--out", str(out), "--images", "12",
           "--shard-size", "2", "--renderer", "mitsuba"]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_a_complete_shard(out)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = json.loads((out / "dataset.json").read_text())
    assert 1 <= len(partial["shards"]) < 6 and partial["state"] == "running"
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "already done" in result.stdout
    keys = keys_in_shards(out)
    assert len(keys) == 12 and set(keys.values()) == {1}
    assert json.loads((out / "dataset.json").read_text())["state"] == "complete"
    assert not list(out.rglob("*.tmp*"))


def test_a_second_run_into_the_same_folder_is_refused(tmp_path):
    with FolderLock(tmp_path):
        result = subprocess.run(
            [sys.executable, "-m", "synthgen.cli", "render", str(SMOKE), "--out", str(tmp_path), "--images", "2"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert result.returncode == 1
    assert "another synthgen render is writing here" in result.stderr


def test_a_folder_of_another_config_is_refused(tmp_path):
    run_render(smoke_config(images=2, shard_size=2), tmp_path, progress=False)
    with pytest.raises(RuntimeError, match="holds a dataset of another config"):
        run_render(smoke_config(images=4, shard_size=2), tmp_path, progress=False)


def test_ray_auto_without_a_cluster_is_a_one_line_error_naming_both_ways_out(tmp_path, monkeypatch, capsys):
    """No cluster is started: ray.init raises what Ray raises when `address="auto"` finds none."""
    import ray

    from synthgen.cli import main

    calls = []

    def no_cluster(address=None, **kwargs):
        calls.append(address)
        raise ConnectionError(  # ray._private.services.canonicalize_bootstrap_address_or_die, Ray 2.x
            "Could not find any running Ray instance. Please specify the one to connect to by setting the "
            "`--address` flag or `RAY_ADDRESS` environment variable."
        )

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(ray, "init", no_cluster)
    out = tmp_path / "data"
    assert main(["render", str(SMOKE), "--out", str(out), "--images", "2", "--ray", "auto"]) == 1
    err = capsys.readouterr().err
    assert calls == ["auto"]
    assert err.startswith("synthgen: error: --ray auto: no running Ray cluster found (Could not find any running")
    assert err.count("\n") == 1 and "Traceback" not in err and "--address" not in err
    assert "use --ray local to start a local cluster here" in err
    assert "`ray start --head` and rerun with --ray auto" in err
    assert not out.exists()  # refused before anything is written
    with pytest.raises(RuntimeError, match=r"^--ray ray://head:10001: cannot connect to a Ray cluster at ray://head"):
        run_render(smoke_config(), tmp_path / "other", progress=False, ray_address="ray://head:10001")
    assert calls == ["auto", "ray://head:10001"]


def test_local_ray_cluster_gives_the_same_annotations_as_local_workers(tmp_path):
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_render(smoke_config(), tmp_path / "ray", workers=2, progress=False, ray_address="auto")
    finally:
        ray.shutdown()
    run_render(smoke_config(), tmp_path / "local", workers=1, progress=False)
    via_ray, local = members_by_key(tmp_path / "ray"), members_by_key(tmp_path / "local")
    assert set(via_ray) == set(local) and len(local) == 8
    for key in local:
        for ext in ("gt.json", "gt_info.json", "mask.json", "mask_visib.json"):
            assert via_ray[key][ext] == local[key][ext], (key, ext)


# `synthgen` run with Python's own SIGINT handler installed whatever disposition it inherits: a
# process started with SIGINT ignored (a job of a non-interactive shell, `trap '' INT`) inherits
# SIG_IGN, and Python then leaves SIGINT ignored, so Ctrl-C would never reach the driver.
CLI_WITH_SIGINT = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from synthgen.cli import main; sys.exit(main(sys.argv[1:]))"
)


def test_ctrl_c_stops_cleanly_keeping_the_complete_shards(tmp_path):
    out = tmp_path / "data"
    cmd = [sys.executable, "-c", CLI_WITH_SIGINT, "render", str(SMOKE), "--out", str(out), "--images", "300",
           "--shard-size", "10", "--renderer", "mitsuba", "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_a_complete_shard(out)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends: the whole process group
    try:
        _, stderr = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("render did not stop within 60 s of Ctrl-C") from None
    assert proc.returncode == 130
    assert "rerun the same command to resume" in stderr and "Traceback" not in stderr
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["state"] == "incomplete" and 1 <= len(manifest["shards"]) < 30


def test_a_crashed_worker_is_replaced_and_its_shard_retried(tmp_path):
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "synthgen.cli", "render", str(SMOKE), "--out", str(out), "--images", "60",
           "--shard-size", "5", "--renderer", "mitsuba", "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_a_complete_shard(out)
    victims = [pid for pid, ppid, cmdline in processes() if ppid == proc.pid and "spawn_main" in cmdline]
    assert victims, "no renderer worker process found"
    os.kill(victims[0], signal.SIGKILL)  # a renderer process dies mid-shard (as a segfault would end it)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    assert "0 retries" not in stdout and "retries" in stdout
    keys = keys_in_shards(out)
    assert len(keys) == 60 and set(keys.values()) == {1}
