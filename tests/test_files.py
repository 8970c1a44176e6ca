"""synthgen.core.files: the one atomic writer, under failure and under two processes at once."""

from __future__ import annotations

import json
import multiprocessing
import os
import re
from fnmatch import fnmatch
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from synthgen.core.files import (
    TEMP_GLOB,
    atomic_open,
    temp_path,
    write_bytes_atomic,
    write_image_atomic,
    write_json_atomic,
    write_text_atomic,
)

WRITES = 200


def payload(writer: int, round_: int) -> dict:
    """A large-ish JSON document (about 60-100 kB) whose size changes every round, so a torn
    file (half of one write, half of another) cannot parse or fails the length check."""
    size = 60_000 + 157 * round_ + 20_000 * writer
    return {"writer": writer, "round": round_, "length": size, "blob": chr(ord("a") + writer) * size}


def _write_many(path: str, writer: int, start) -> None:
    """Child process: wait for the start signal, then write `payload(writer, i)` WRITES times."""
    start.wait(60)
    for i in range(WRITES):
        write_json_atomic(path, payload(writer, i))


def test_temp_path_is_unique_per_call_and_named_for_the_stale_file_glob(tmp_path):
    path = tmp_path / "dataset.json"
    names = {temp_path(path) for _ in range(1000)}
    assert len(names) == 1000
    for name in names:
        assert name.parent == tmp_path
        assert name.name.startswith(f".dataset.json.tmp-{os.getpid()}-")
        assert fnmatch(name.name, TEMP_GLOB)
    assert not fnmatch("dataset.json", TEMP_GLOB) and not fnmatch("shard-000000.tar", TEMP_GLOB)


def test_an_exception_inside_atomic_open_keeps_the_old_file_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "key_to_shard.json"
    write_json_atomic(path, {"a": 0})
    old = path.read_bytes()
    with pytest.raises(RuntimeError, match="disk on fire"), atomic_open(path, "w") as fh:
        fh.write('{"a": 1, "b": ')  # half a document
        fh.flush()
        assert list(tmp_path.glob(TEMP_GLOB)), "the half document should sit under the temporary name"
        raise RuntimeError("disk on fire")
    assert path.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["key_to_shard.json"]


def test_a_failed_first_write_leaves_nothing(tmp_path):
    path = tmp_path / "new.bin"
    with pytest.raises(ValueError, match="boom"), atomic_open(path) as fh:
        fh.write(b"x" * 10_000)
        raise ValueError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_open_refuses_modes_that_do_not_write_a_new_file(tmp_path):
    for mode in ("a", "r+b", "ab"):
        with pytest.raises(ValueError, match=re.escape(f"mode '{mode}'")), atomic_open(tmp_path / "x", mode):
            pass
    assert list(tmp_path.iterdir()) == []


def test_json_text_and_bytes_are_written_exactly(tmp_path):
    data = {"shards": {"b": [1, 2.5], "a": None}, "format_version": 1, "z": "é"}
    write_json_atomic(tmp_path / "m.json", data)
    assert (tmp_path / "m.json").read_bytes() == json.dumps(data, indent=1, sort_keys=True).encode("utf-8")
    write_text_atomic(tmp_path / "t.txt", "line\nzwei é\n", fsync=False)
    assert (tmp_path / "t.txt").read_bytes() == "line\nzwei é\n".encode()
    write_bytes_atomic(tmp_path / "b.bin", b"\x00\xff" * 3)
    write_bytes_atomic(tmp_path / "b.bin", b"new")  # replaces
    assert (tmp_path / "b.bin").read_bytes() == b"new"
    assert not list(tmp_path.glob(TEMP_GLOB))


def test_images_are_the_bytes_pil_writes_in_the_format_of_the_extension(tmp_path):
    image = Image.fromarray(np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8))
    for ext in ("png", "jpg"):
        image.save(tmp_path / f"direct.{ext}")
        write_image_atomic(tmp_path / f"atomic.{ext}", image)
        assert (tmp_path / f"atomic.{ext}").read_bytes() == (tmp_path / f"direct.{ext}").read_bytes()
    with pytest.raises(ValueError, match=r"sheet\.nope: unknown image extension"):
        write_image_atomic(tmp_path / "sheet.nope", image)
    assert not (tmp_path / "sheet.nope").exists() and not list(tmp_path.glob(TEMP_GLOB))


@pytest.mark.slow
def test_two_processes_writing_one_json_file_never_show_a_reader_half_a_file(tmp_path):
    path = tmp_path / "dataset.json"
    write_json_atomic(path, payload(9, 0))
    ctx = multiprocessing.get_context("spawn")
    start = ctx.Event()
    writers = [ctx.Process(target=_write_many, args=(str(path), w, start)) for w in (0, 1)]
    for p in writers:
        p.start()
    start.set()
    reads, seen = 0, set()
    try:
        while any(p.is_alive() for p in writers):
            text = path.read_text()
            try:
                doc = json.loads(text)
            except ValueError as exc:
                raise AssertionError(f"read {reads}: torn file ({len(text)} chars): {exc}") from None
            assert len(doc["blob"]) == doc["length"] and set(doc["blob"]) <= {chr(ord("a") + doc["writer"])}
            seen.add(doc["writer"])
            reads += 1
    finally:
        for p in writers:
            p.join(120)
    assert [p.exitcode for p in writers] == [0, 0], "a writer crashed (e.g. on the other's temporary file)"
    assert reads > 10 and {0, 1} <= seen, (reads, seen)
    last = json.loads(path.read_text())
    assert last == payload(last["writer"], WRITES - 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset.json"], "a temporary file was left behind"


def test_shard_writers_of_one_path_do_not_share_a_temporary_file(tmp_path):
    from synthgen.dataset.shards import ShardWriter

    final = tmp_path / "shard-000000.tar"
    first, second = ShardWriter(final), ShardWriter(final)
    try:
        assert first.tmp_path != second.tmp_path
        assert all(fnmatch(w.tmp_path.name, TEMP_GLOB) for w in (first, second))
    finally:
        first.abort()
        second.abort()
    assert list(Path(tmp_path).iterdir()) == []
