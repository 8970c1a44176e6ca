"""Online generation (train.data.streams.OnlineStream, synthgen.dataset.online, `python -m train ppn --online`).

Real Mitsuba renders of a tiny scene (64x48, 1 spp, one or two dice): the online path gives a
render's annotations, masks, camera and depth byte for byte for the same key (the image to float
rounding), workers and epochs never share a key, a resumed run continues
the stream without repeating a key, the --cache folder passes `synthgen check` and reads back, and
a resume with other online settings is refused naming them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from sample_factory import tiny_scene_yaml

from synthgen.dataset.online import (
    ONLINE_FIRST_SHARD,
    OnlineCache,
    load_online_config,
    online_seed_path,
    prepare_cache,
)
from synthgen.dataset.pipeline import run_render
from synthgen.dataset.sample_maker import sample_key
from synthgen.dataset.shards import iter_shard
from synthgen.qa import check_dataset
from train.__main__ import main
from train.data.streams import OnlineSource, OnlineStream, ShardStream, StreamOptions, make_loader
from train.run.distributed import TRACE_ENV
from train.run.jobs import TrainJob
from train.run.loop import train_run
from train.run.run_folder import TrainSettings

pytestmark = pytest.mark.slow

TINY = tiny_scene_yaml("tiny_online", seed=3, images=4)
# Mitsuba's LLVM render repeats only to float rounding (the metered exposure differs in the 8th digit
# between two processes), so its timings (every "*_seconds" entry) and metering are left out and the
# image may move by 1 level; every annotation, the camera, the depth and the spec are exact.


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "tiny_online.yaml"
    path.write_text(TINY)
    return path


def _keys(epoch: int, images: int, first: int = ONLINE_FIRST_SHARD, size: int = 2) -> list[str]:
    return [sample_key(*online_seed_path(first, epoch, n, images, size)) for n in range(images)]


def _exact_part(data: bytes) -> dict:
    """KEY.synthgen.json without what is not a function of the key (timings, the exposure's metering)."""
    ours = json.loads(data)
    ours["render"] = {k: v for k, v in ours["render"].items() if not k.endswith("_seconds")}
    exposure = ours["render"].pop("exposure")
    ours["render"]["exposure_settings"] = {k: v for k, v in exposure.items() if not k.startswith(("metered", "gain"))}
    return ours


def _same_image(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and float((a - b).abs().max()) <= 1.5 / 255


def test_the_online_path_gives_the_samples_synthgen_render_writes_for_the_same_keys(scene, tmp_path):
    dataset = tmp_path / "rendered"
    run_render(load_online_config(scene), dataset, workers=1, progress=False)
    cache = tmp_path / "cache"
    options = StreamOptions(decode_masks=True, rank=0, world_size=1)
    stream = OnlineStream(OnlineSource(str(scene), first_shard=0, cache=str(cache)), options)
    online = list(stream)
    stream.close()
    rendered = list(ShardStream(dataset, shuffle_shards=False, options=options))
    assert [s.key for s in online] == [s.key for s in rendered] == _keys(0, 4, first=0)
    for a, b in zip(online, rendered, strict=True):
        assert _same_image(a.image, b.image), a.key
        for field in dataclasses.fields(a):
            x, y = getattr(a, field.name), getattr(b, field.name)
            if field.name != "image":
                assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y, (a.key, field.name)
    # One worker, in order, shards of shard_size: the cache holds the render's shards member for member.
    for name in ("shard-000000.tar", "shard-000001.tar"):
        ours, theirs = dict(iter_shard(cache / name)), dict(iter_shard(dataset / name))
        assert list(ours) == list(theirs)
        for key, fields in theirs.items():
            assert set(ours[key]) == set(fields)
            for ext in ("gt.json", "gt_info.json", "mask.json", "mask_visib.json", "camera.json", "depth.png"):
                assert ours[key][ext] == fields[ext], (key, ext)
            assert _exact_part(ours[key]["synthgen.json"]) == _exact_part(fields["synthgen.json"]), key
    report = check_dataset(cache)
    assert report.ok, report.text()
    manifest = json.loads((cache / "dataset.json").read_text())
    assert manifest["online"]["first_shard"] == 0 and manifest["state"] == "complete"
    with pytest.raises(ValueError, match=r"dataset.json: --cache .* not an online cache"):
        prepare_cache(dataset, load_online_config(scene), 0)


def test_two_workers_and_two_epochs_never_make_the_same_key_and_the_cache_passes_check(scene, tmp_path):
    cache = tmp_path / "cache"
    source = OnlineSource(str(scene), epoch_images=3, cache=str(cache))
    loader = make_loader(source, batch_size=1, num_workers=2, shuffle_shards=True, shuffle_buffer=8)
    seen: list[str] = []
    for epoch in range(2):
        loader.dataset.set_epoch(epoch)
        keys = [k for batch in loader for k in batch.key]
        # batch b comes from worker b % 2, and worker w renders images w, w + 2, ...: the epoch in order.
        assert keys == _keys(epoch, 3), (epoch, keys)
        seen += keys
    del loader  # the workers exit (a partial cache shard would be dropped here)
    assert len(set(seen)) == len(seen) == 6
    assert min(int(k.split("_")[0]) for k in seen) == ONLINE_FIRST_SHARD
    report = check_dataset(cache)
    assert report.ok, report.text()
    back = [s.key for s in ShardStream(cache, shuffle_shards=False, options=StreamOptions(rank=0, world_size=1))]
    assert sorted(back) == sorted(seen)  # each worker's 2 epochs filled whole shards of 2
    assert not [p.name for p in cache.iterdir() if p.name.startswith(".") and p.name != ".synthgen.lock"]


def test_skip_arithmetic_counts_each_workers_batches_and_the_reused_samples(scene):
    stream = OnlineStream(OnlineSource(str(scene), reuse=1), StreamOptions(rank=0, world_size=1))
    stream.set_epoch(2)
    assert stream.skip_batches(3, 2, 2) == 0  # the loop reads nothing again
    # batches 0 and 2 came from worker 0 (4 samples, 2 of them fresh), batch 1 from worker 1 (2, 1 fresh)
    assert stream._fresh_skipped(2, 0, 2) == 2
    assert stream._fresh_skipped(2, 1, 2) == 1
    assert stream._fresh_skipped(3, 0, 2) == 0  # another epoch starts at its beginning
    with pytest.raises(RuntimeError, match="num_workers=2, the DataLoader has 3"):
        stream._fresh_skipped(2, 0, 3)


def test_a_partial_cache_shard_is_dropped_and_dead_writers_temporaries_are_removed(scene, tmp_path):
    config = load_online_config(scene)
    cache = tmp_path / "cache"
    cache.mkdir()
    dead, alive = cache / ".online-999999999-00000000.tar", cache / f".x.tar.tmp-{os.getpid()}-00000000"
    dead.write_bytes(b"x")
    alive.write_bytes(b"x")
    prepare_cache(cache, config, ONLINE_FIRST_SHARD)
    assert not dead.exists() and alive.exists()
    alive.unlink()
    writer = OnlineCache(cache, config, ONLINE_FIRST_SHARD)
    writer.add("1000000_000000", {"1000000_000000.gt.json": b"[]"})  # one of shard_size 2
    writer.close()
    assert sorted(p.name for p in cache.iterdir()) == [".synthgen.lock", "models"]


SETTINGS = replace(TrainSettings(), epochs=2, batch_size=2, num_workers=2, val_every=0)  # what the CLI below builds
CLI = "--size tiny --input-size 64 --epochs 2 --batch-size 2 --workers 2 --val-every 0 --no-progress".split()


@pytest.fixture(scope="module")
def resumed_run(scene, tmp_path_factory) -> tuple[Path, list[dict]]:
    """An online PPN run stopped after 1 of its 4 steps (train.run.loop), then resumed by the CLI; its trace."""

    root = tmp_path_factory.mktemp("online_run")
    run, trace = root / "run", root / "trace"
    source = OnlineSource(str(scene))  # 4 images: each of the 2 workers makes one batch of 2 per epoch
    settings = dataclasses.replace(SETTINGS, method_options={"input_size": 64})
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(TRACE_ENV, str(trace))
        stopped = train_run(
            TrainJob(source, run, settings=settings), progress=False, stop_after_steps=1, log=lambda s: None
        )
        assert stopped == {"step": 1, "stopped": True}
        assert main(["ppn", "--online", str(scene), "--out", str(run), *CLI]) == 0
    rows = [json.loads(line) for line in (trace / "rank-0.jsonl").read_text().splitlines()]
    return run, [r for r in rows if "keys" in r]


def test_a_resumed_online_run_continues_the_stream_and_never_repeats_a_key(resumed_run):
    run, batches = resumed_run
    assert [b["step"] for b in batches] == [0, 1, 2, 3]
    keys = [k for b in batches for k in b["keys"]]
    assert len(set(keys)) == len(keys) == 8
    # Epoch 0: worker 0's batch (images 0, 2) before the stop, worker 1's (1, 3) after it, not rendered twice.
    assert batches[0]["keys"] == [_keys(0, 4)[0], _keys(0, 4)[2]]
    assert batches[1]["keys"] == [_keys(0, 4)[1], _keys(0, 4)[3]]
    assert sorted(keys) == sorted(_keys(0, 4) + _keys(1, 4))
    meta = json.loads((run / "run.json").read_text())
    assert meta["online"]["first_shard"] == ONLINE_FIRST_SHARD and meta["online"]["epoch_images"] == 4
    assert meta["data"] is None and (run / "models" / "models_info.json").exists()
    assert meta["train_samples"] == 4 and meta["max_objects"] == 8


def test_a_resume_with_other_online_settings_is_refused_naming_them(resumed_run, scene, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(resumed_run[0], run)
    status = main(["ppn", "--online", str(scene), "--out", str(run), *CLI, "--online-reuse", "1",
                   "--online-images", "6"])  # fmt: skip
    assert status == 2
    err = capsys.readouterr().err
    assert "other online settings" in err and "reuse: 0 -> 1" in err and "epoch_images: 4 -> 6" in err, err
    assert main(["ppn", "--data", str(tmp_path / "shard-{000000..000001}.tar"), "--out", str(run), *CLI]) == 2
    assert "online: --online -> --data" in capsys.readouterr().err


def test_online_options_without_online_and_both_sources_are_usage_errors(tmp_path, capsys):
    run = str(tmp_path / "run")
    assert (
        main(["ppn", "--data", str(tmp_path), "--out", run, "--cache", str(tmp_path / "c"), "--online-reuse", "2"]) == 2
    )
    assert "--online-reuse, --cache only apply with --online SCENE.yaml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["ppn", "--data", str(tmp_path), "--online", "scene.yaml", "--out", run])
    assert "not allowed with argument" in capsys.readouterr().err


def test_an_online_run_stopped_mid_epoch_refuses_a_resume_with_other_workers(scene, tmp_path, capsys):

    run = tmp_path / "run"
    settings = dataclasses.replace(SETTINGS, method_options={"input_size": 64})
    train_run(
        TrainJob(OnlineSource(str(scene)), run, settings=settings),
        progress=False,
        stop_after_steps=1,
        log=lambda s: None,
    )
    one_worker = [a if a != "2" or CLI[i - 1] != "--workers" else "1" for i, a in enumerate(CLI)]
    assert main(["ppn", "--online", str(scene), "--out", str(run), *one_worker]) == 2
    err = capsys.readouterr().err
    assert "middle of epoch 0 with --workers 2" in err and "resume it with --workers 2" in err, err


def test_marn_trains_online_from_blender_renders_with_no_dataset_on_disk(scene, tmp_path):
    # The MARN method and the Blender renderer on the online path: one epoch of the tiny scene
    # (4 images, batches of 2, one renderer process), with its crops rendered by MARN's Mitsuba.
    run = tmp_path / "marn"
    args = ["marn", "--online", str(scene), "--online-renderer", "blender", "--out", str(run), "--epochs", "1",
            "--batch-size", "2", "--workers", "1", "--crop-size", "64", "--crops-per-image", "1", "--spp", "1",
            "--flow-freeze-epochs", "0", "--val-every", "0", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    meta = json.loads((run / "run.json").read_text())
    assert meta["method"] == "marn" and meta["data"] is None and meta["train_samples"] == 4
    assert meta["online"]["renderer"] == "blender"
    assert (run / "checkpoints" / "last.pt").is_file()
    assert not list(tmp_path.rglob("*.tar")), "an online run without --cache writes no shard"
