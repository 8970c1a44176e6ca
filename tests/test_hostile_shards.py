"""Hostile or broken shards: every reader names the shard, key and member, or skips and counts.

Each hostile tar is made here with tarfile from a small dataset imported from a hand-made
BOP split (test_bop_convert.write_bop_split; no renderer).
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import test_bop_convert as bop_fixtures
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from synthgen.cli import main
from synthgen.dataset.bop_convert import BopFormatError, export_bop, import_bop
from synthgen.dataset.shards import SampleError, ShardError, SkippedSamples, decode_sample, iter_shard, sha256_file
from synthgen.inspect.preview import write_preview
from synthgen.inspect.qa import check_dataset
from synthgen.inspect.stats import dataset_stats

SHARD = "shard-000000.tar"


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    """An imported dataset: 4 images in 2 shards (shard-000000.tar holds 3)."""
    root = tmp_path_factory.mktemp("hostile")
    split, models = bop_fixtures.write_bop_split(root / "bop")
    return import_bop(split, models, root / "ds", shard_size=3)


@pytest.fixture
def dataset(clean, tmp_path) -> Path:
    """A fresh copy of the clean dataset to break."""
    import shutil

    return Path(shutil.copytree(clean, tmp_path / "ds"))


def raw_members(path: Path) -> list[tuple[tarfile.TarInfo, bytes]]:
    with tarfile.open(path) as tar:
        return [(info, tar.extractfile(info).read()) for info in tar.getmembers()]


def write_tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes]]) -> None:
    with tarfile.open(path, "w", format=tarfile.GNU_FORMAT) as tar:
        for info, data in members:
            info.size = len(data) if info.isfile() else 0
            tar.addfile(info, io.BytesIO(data) if info.isfile() else None)


def rewrite(dataset: Path, change) -> Path:
    """Apply change(members) -> members to shard-000000.tar; keep dataset.json's checksum in step."""
    path = dataset / SHARD
    write_tar(path, change(raw_members(path)))
    manifest_file = dataset / "dataset.json"
    manifest = json.loads(manifest_file.read_text())
    manifest["shards"][SHARD].update(sha256=sha256_file(path), bytes=path.stat().st_size)
    manifest_file.write_text(json.dumps(manifest))
    return path


def first_key(dataset: Path) -> str:
    return next(iter_shard(dataset / SHARD))[0]


def replace_member(name_end: str, data: bytes):
    """A change that replaces the first sample's member ending in name_end."""

    def change(members):
        key = members[0][0].name.split(".")[0]
        return [(i, data if i.name == f"{key}.{name_end}" else d) for i, d in members]

    return change


def edit_json(member: str, edit):
    """A change that rewrites the first sample's JSON member with edit(value) -> value."""

    def change(members):
        key = members[0][0].name.split(".")[0]
        out = []
        for info, data in members:
            if info.name == f"{key}.{member}":
                data = json.dumps(edit(json.loads(data))).encode()
            out.append((info, data))
        return out

    return change


def link_member(kind: bytes, nth: int = 0):
    """A change that turns the rgb member of sample `nth` into a symlink or hardlink."""

    def change(members):
        images = [info for info, _ in members if info.name.endswith((".rgb.png", ".rgb.jpg"))]
        for info, _ in members:
            if info is images[nth]:
                info.type, info.linkname = kind, "/etc/passwd"
        return [(info, b"" if info is images[nth] else data) for info, data in members]

    return change


def renamed(name: str):
    """A change that renames the first member (the first sample's image) to `name`."""

    def change(members):
        members[0][0].name = name
        return members

    return change


def keys_of(path: Path, skipped: SkippedSamples) -> list[str]:
    return [key for key, _ in iter_shard(path, skipped.handle)]


# ----------------------------------------------------------------------------- tar level


@pytest.mark.parametrize("kind, word", [(tarfile.SYMTYPE, "symlink"), (tarfile.LNKTYPE, "hardlink")])
def test_link_member_is_a_sample_error_naming_shard_and_member(dataset, kind, word):
    key = first_key(dataset)
    path = rewrite(dataset, link_member(kind))
    with pytest.raises(SampleError, match=rf"{SHARD}: '{key}\.rgb\.\w+': is a {word} to '/etc/passwd'") as info:
        list(iter_shard(path))
    assert (info.value.key, info.value.shard) == (key, str(path))


def test_link_member_under_skip_drops_its_sample_and_keeps_the_others(dataset):
    all_keys = [k for k, _ in iter_shard(dataset / SHARD)]
    path = rewrite(dataset, link_member(tarfile.SYMTYPE))
    skipped = SkippedSamples("skip")
    assert keys_of(path, skipped) == all_keys[1:]
    assert (skipped.samples, skipped.shards) == (1, 0)


@pytest.mark.parametrize("name", ["../../escaped.rgb.png", "/tmp/absolute.rgb.png", "a/../../b.rgb.png"])
def test_member_name_that_leaves_the_folder_is_rejected_by_name(dataset, name):
    path = rewrite(dataset, renamed(name))
    with pytest.raises(SampleError, match=r"unsafe member name") as info:
        list(iter_shard(path))
    assert repr(name) in str(info.value) and str(path) in str(info.value)


def test_export_under_skip_writes_nothing_outside_its_folder_for_a_dotdot_member(dataset, tmp_path):
    rewrite(dataset, renamed("../../escaped.rgb.png"))
    out = export_bop(dataset, tmp_path / "out" / "bop", on_error="skip")
    written = [p for p in tmp_path.rglob("*escaped*")]
    assert written == [] and (out / "models").is_dir()


def test_oversize_member_is_refused_from_its_header_before_its_data_is_read(dataset, monkeypatch):
    key = first_key(dataset)
    path = rewrite(dataset, replace_member("depth.png", b"\0" * 300_000))
    monkeypatch.setenv("SYNTHGEN_MAX_MEMBER_MB", "0.25")  # the images and JSON are far smaller
    read = []
    extract = tarfile.TarFile.extractfile
    monkeypatch.setattr(tarfile.TarFile, "extractfile", lambda self, m: read.append(m.name) or extract(self, m))
    with pytest.raises(SampleError, match=rf"'{key}\.depth\.png': is 300000 bytes, over the cap of 262144 bytes"):
        list(iter_shard(path))
    assert f"{key}.depth.png" not in read


def test_bad_member_cap_setting_is_named(dataset, monkeypatch):
    monkeypatch.setenv("SYNTHGEN_MAX_MEMBER_MB", "lots")
    with pytest.raises(ValueError, match="SYNTHGEN_MAX_MEMBER_MB='lots'"):
        list(iter_shard(dataset / SHARD))


def test_truncated_tar_under_skip_keeps_the_samples_before_the_cut_and_counts_the_shard(dataset):
    path = dataset / SHARD
    all_keys = [k for k, _ in iter_shard(path)]
    data = path.read_bytes()
    cut = next(i.offset_data for i, _ in raw_members(path) if i.name.startswith(all_keys[1]) and "gt.json" in i.name)
    path.write_bytes(data[: cut + 10])
    with pytest.raises(ShardError, match=rf"{SHARD}: truncated or corrupt tar"):
        list(iter_shard(path))
    skipped = SkippedSamples("skip")
    assert keys_of(path, skipped) == all_keys[:1]
    assert (skipped.samples, skipped.shards) == (0, 1)


# ----------------------------------------------------------------------------- sample level


def members_of(dataset: Path) -> tuple[str, dict[str, bytes]]:
    return next(iter_shard(dataset / SHARD))


def json_edit(edit):
    return lambda data: json.dumps(edit(json.loads(data))).encode()


def set_rle_size(masks):
    masks["0"]["size"] = [masks["0"]["size"][0] + 1, masks["0"]["size"][1]]
    return masks


def short_counts(masks):
    masks["0"]["counts"][-1] += 1
    return masks


def nan_pose(gt):
    gt[0]["cam_t_m2c"][2] = math.nan
    return gt


def scaled_rotation(gt):
    gt[0]["cam_R_m2c"] = (2.0 * np.asarray(gt[0]["cam_R_m2c"])).tolist()
    return gt


def mirrored_rotation(gt):
    R = np.asarray(gt[0]["cam_R_m2c"]).reshape(3, 3)
    gt[0]["cam_R_m2c"] = (R * [[1], [1], [-1]]).reshape(-1).tolist()  # orthonormal, det -1
    return gt


HOSTILE_MEMBERS = {
    "gt.json not JSON": ("gt.json", lambda d: d[:-3], r"gt\.json: not valid JSON"),
    "gt_info.json not JSON": ("gt_info.json", lambda d: b"{" + d, r"gt_info\.json: not valid JSON"),
    "camera.json not JSON": ("camera.json", lambda d: b"\xff\xfe", r"camera\.json: not valid JSON"),
    "gt.json record without cam_R": (
        "gt.json", json_edit(lambda g: [{"obj_id": 1}]), r"gt\.json: instance 0: no 'cam_R_m2c'"
    ),
    "gt.json records not objects": ("gt.json", json_edit(lambda g: [1, 2]), r"gt\.json: instance 0: expected a JSON"),
    "gt_info.json rows not objects": (
        "gt_info.json", json_edit(lambda g: [None] * len(g)), r"gt_info\.json: instance 0: expected a JSON object"
    ),
    "mask of the wrong size": ("mask.json", json_edit(set_rle_size), r"mask\.json: instance 0: RLE size \[\d+, \d+\]"),
    "RLE counts not H*W": ("mask_visib.json", json_edit(short_counts), r"mask_visib\.json: instance 0: RLE counts sum"),
    "NaN translation": ("gt.json", json_edit(nan_pose), r"gt\.json: instance 0: .*non-finite"),
    "scaled rotation": ("gt.json", json_edit(scaled_rotation), r"gt\.json: instance 0: cam_R_m2c .* is not a rotation"),
    "mirrored rotation": ("gt.json", json_edit(mirrored_rotation), r"gt\.json: instance 0: .* not a rotation .*det -1"),
    "zero depth_scale": (
        "camera.json", json_edit(lambda c: {**c, "depth_scale": 0.0}), r"camera\.json: depth_scale 0\.0: expected a"
    ),
    "negative depth_scale": (
        "camera.json", json_edit(lambda c: {**c, "depth_scale": -0.1}), r"camera\.json: depth_scale -0\.1"
    ),
    "deeply nested JSON": ("synthgen.json", lambda d: b"[" * 100_000, r"synthgen\.json: not valid JSON"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(HOSTILE_MEMBERS))
def test_hostile_member_is_a_sample_error_naming_shard_key_and_member(dataset, case):
    member, edit, message = HOSTILE_MEMBERS[case]
    key, members = members_of(dataset)
    bad = {**members, member: edit(members[member])}
    with pytest.raises(SampleError, match=rf"^{dataset / SHARD}:{key}: {message}") as info:
        decode_sample(bad, source=f"{dataset / SHARD}:{key}", key=key)
    assert (info.value.key, info.value.member) == (key, member)


def test_huge_rle_size_is_refused_before_the_mask_is_allocated(dataset):
    key, members = members_of(dataset)
    masks = json.loads(members["mask.json"])
    masks["0"] = {"size": [200_000, 200_000], "counts": [40_000_000_000]}  # 40 GB as a bool mask
    with pytest.raises(SampleError, match=r"mask\.json: instance 0: RLE size \[200000, 200000\]"):
        decode_sample({**members, "mask.json": json.dumps(masks).encode()}, key=key)


# ----------------------------------------------------------------------------- each reader, raise and skip


def break_first_sample(dataset: Path) -> str:
    """Make the first sample's gt.json a NaN pose; returns its key."""
    key = first_key(dataset)
    rewrite(dataset, edit_json("gt.json", nan_pose))
    return key


def read_with_stream(dataset: Path, on_error: str) -> tuple[list[str], int]:
    from train.data.streams import ShardStream, StreamOptions

    stream = ShardStream(dataset, shuffle_shards=False, on_error=on_error, options=StreamOptions(rank=0, world_size=1))
    keys = [s.key for s in stream]
    return keys, stream.skipped


READERS = {
    "stats": lambda d, e, tmp: (lambda s: (s["keys"], s["skipped"].samples))(dataset_stats(d, on_error=e)),
    "preview": lambda d, e, tmp: (write_preview(d, tmp / "p.png", n=8, pick="first", on_error=e), None),
    "export-bop": lambda d, e, tmp: (export_bop(d, tmp / "bop", on_error=e), None),
    "stream": lambda d, e, tmp: read_with_stream(d, e),
}


@pytest.mark.parametrize("reader", list(READERS))
def test_reader_under_raise_names_shard_key_and_member_of_a_bad_sample(dataset, tmp_path, reader):
    key = break_first_sample(dataset)
    with pytest.raises(ShardError, match=rf"{SHARD}:{key}: gt\.json: instance 0: .*non-finite"):
        READERS[reader](dataset, "raise", tmp_path)


@pytest.mark.parametrize("reader", list(READERS))
def test_reader_under_skip_leaves_out_the_bad_sample_and_keeps_the_rest(dataset, tmp_path, reader, capfd):
    key = break_first_sample(dataset)
    result, skipped = READERS[reader](dataset, "skip", tmp_path)
    if reader in ("stats", "stream"):
        assert key not in result and len(result) == 3 and skipped == 1
    elif reader == "export-bop":
        scene_gt = json.loads((result / f"{key[:6]}" / "scene_gt.json").read_text())
        assert str(int(key[7:])) not in scene_gt
    if reader in ("preview", "export-bop"):
        assert f"skipped 1 bad sample (--on-error skip); first: {dataset / SHARD}:{key}" in capfd.readouterr().err


def test_check_reports_every_bad_sample_and_checks_the_rest(dataset):
    keys = [k for k, _ in iter_shard(dataset / SHARD)]
    break_first_sample(dataset)
    rewrite(dataset, link_member(tarfile.SYMTYPE, nth=1))  # the next image of the shard a link
    report = check_dataset(dataset)
    decode = [(f.shard, f.key) for f in report.failures if f.check == "decode"]
    assert decode == [(SHARD, keys[0]), (SHARD, keys[1])]
    assert report.exit_code == 1 and report.checked_samples == 3  # the link's sample is never read


def test_cli_stats_exits_2_naming_the_sample_and_skip_exits_0(dataset, tmp_path, capsys):
    key = break_first_sample(dataset)
    assert main(["stats", str(dataset), "--out", str(tmp_path / "s.png")]) == 2
    assert f"{SHARD}:{key}: gt.json" in capsys.readouterr().err
    assert main(["stats", str(dataset), "--out", str(tmp_path / "s.png"), "--on-error", "skip"]) == 0
    assert "skipped 1 bad sample" in capsys.readouterr().err


def test_cli_export_of_a_link_member_prints_one_line_and_no_traceback(dataset, tmp_path):
    rewrite(dataset, link_member(tarfile.SYMTYPE))
    run = subprocess.run(
        [sys.executable, "-m", "synthgen.cli", "export-bop", str(dataset), "--out", str(tmp_path / "bop")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and "is a symlink to '/etc/passwd'" in run.stderr
    assert not (tmp_path / "bop").exists()


def test_export_of_a_bad_mask_under_raise_is_a_bop_format_error(dataset, tmp_path):
    rewrite(dataset, edit_json("mask.json", short_counts))
    with pytest.raises(BopFormatError, match=r"mask\.json: instance 0: RLE counts sum"):
        export_bop(dataset, tmp_path / "bop")


# ----------------------------------------------------------------------------- fuzzing


@pytest.fixture(scope="module")
def clean_bytes(clean) -> bytes:
    return (clean / SHARD).read_bytes()


def mutate(data: bytes, draw) -> bytes:
    kind = draw(st.sampled_from(["flip", "truncate", "splice", "header"]))
    if kind == "flip":
        out = bytearray(data)
        for i in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=16)):
            out[i] ^= draw(st.integers(1, 255))
        return bytes(out)
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    if kind == "header":  # garbage in a header's size, type or name field (the first 512-byte blocks)
        block = draw(st.integers(0, min(8, len(data) // 512 - 1))) * 512
        offset = block + draw(st.sampled_from([0, 100, 124, 148, 156, 157, 345]))
        junk = draw(st.binary(min_size=1, max_size=12))
        return data[:offset] + junk + data[offset + len(junk) :]
    a, b = sorted(draw(st.lists(st.integers(0, len(data)), min_size=2, max_size=2)))
    c = draw(st.integers(0, len(data)))
    return data[:c] + data[a:b] + data[c:]  # a block range copied in elsewhere: members spliced


def read_everything(path: Path) -> None:
    for on_error in ("raise", "skip"):
        skipped = SkippedSamples(on_error)
        try:
            for key, members in iter_shard(path, skipped.handle, max_bytes=1 << 20):
                try:
                    decode_sample(members, key=key)
                except SampleError as exc:
                    skipped.handle(exc)
        except ShardError:
            assert on_error == "raise"


@settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_shard_raises_only_our_errors_and_never_hangs(clean_bytes, tmp_path, data):
    path = tmp_path / "fuzz.tar"
    path.write_bytes(mutate(clean_bytes, data.draw))
    read_everything(path)


@settings(max_examples=60, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=4096))
def test_random_bytes_raise_only_our_errors(tmp_path, blob):
    path = tmp_path / "random.tar"
    path.write_bytes(blob)
    read_everything(path)


def test_train_on_error_option_reaches_the_shard_stream(dataset, tmp_path):
    from train.__main__ import _parser, _train_settings
    from train.data.streams import make_loader

    args = ["ppn", "--data", str(dataset), "--out", str(tmp_path / "run")]
    settings = _train_settings(_parser().parse_args([*args, "--on-error", "skip"]))
    for train in (True, False):  # the training and the validation loaders; their workers get the stream as it is
        assert make_loader(dataset, input_size=64, **settings.loader_kwargs(train, 8)).dataset.on_error == "skip"
    default = _train_settings(_parser().parse_args(args))
    assert make_loader(dataset, input_size=64, **default.loader_kwargs(True, 8)).dataset.on_error == "raise"
