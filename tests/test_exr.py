"""read_exr (synthgen.render.blender) on EXRs that OpenImageIO writes here: exact values in
every channel type, any layout and lossless compression, and errors that name the file.

No Blender: tests/test_render_blender.py reads the compositor's own EXRs through the backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from synthgen.render.blender import read_exr


def _write_exr(
    path: Path,
    channels: dict[str, np.ndarray],
    formats: tuple[str, ...] | None = None,
    compression: str = "none",
    tile: tuple[int, int] | None = None,
) -> Path:
    """Write (H, W) planes as one EXR part; `formats` per channel ("float", "half", "uint").

    The pixels go in as one buffer of the first plane's dtype; OpenImageIO converts it to
    each channel's type (normalising when the buffer and the channel differ in kind).
    """
    names = tuple(channels)
    planes = np.stack([channels[n] for n in names], axis=-1)
    formats = formats or ("float",) * len(names)
    height, width = planes.shape[:2]
    spec = oiio.ImageSpec(width, height, len(names), oiio.TypeDesc(formats[0]))
    spec.channelnames = names
    if len(set(formats)) > 1:
        spec.channelformats = tuple(oiio.TypeDesc(f) for f in formats)
    spec.attribute("compression", compression)
    if tile is not None:
        spec.tile_width, spec.tile_height = tile
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(planes), out.geterror()
    out.close()
    return path


def _floats(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """Awkward float32 values: tiny, huge (Cycles' 1e10 background depth), negative, zero."""
    rng = np.random.default_rng(seed)
    values = (rng.standard_normal(shape) * 10.0 ** rng.integers(-8, 8, shape)).astype(np.float32)
    values.flat[:3] = (1e10, 0.0, -0.0)
    return values


def _assert_bitwise_equal(got: np.ndarray, expected: np.ndarray) -> None:
    assert got.dtype == expected.dtype and got.shape == expected.shape, (got.dtype, got.shape, expected.shape)
    np.testing.assert_array_equal(got.view(np.uint32), expected.view(np.uint32))


def test_float_channels_come_back_bit_exact_top_row_first(tmp_path):
    planes = {"R": _floats((5, 7), 1), "G": _floats((5, 7), 2), "B": _floats((5, 7), 3), "A": _floats((5, 7), 4)}
    planes["R"][0, :] = 123.0  # the top row (y = 0 in the file)
    got = read_exr(_write_exr(tmp_path / "rgba.exr", planes))
    assert sorted(got) == ["A", "B", "G", "R"]
    for name, expected in planes.items():
        _assert_bitwise_equal(got[name], expected)
    assert np.all(got["R"][0] == 123.0) and not np.all(got["R"][1] == 123.0)


def test_single_channel_pass_keeps_its_name(tmp_path):
    ids = np.arange(12, dtype=np.float32).reshape(3, 4)
    got = read_exr(_write_exr(tmp_path / "ids.exr", {"V": ids}))
    assert list(got) == ["V"]
    _assert_bitwise_equal(got["V"], ids)


def test_half_channels_widen_exactly_to_float32(tmp_path):
    half = _floats((4, 6)).clip(-6e4, 6e4).astype(np.float16).astype(np.float32)  # representable in half
    full = _floats((4, 6), 5)
    got = read_exr(_write_exr(tmp_path / "mixed.exr", {"h": half, "f": full}, formats=("half", "float")))
    _assert_bitwise_equal(got["h"], half)
    _assert_bitwise_equal(got["f"], full)


def test_uint_channels_stay_raw_uint32(tmp_path):
    counts = np.array([[7, 2**31 + 5, 2**32 - 1], [0, 1, 2**24 + 1]], dtype=np.uint32)  # not exact as float32
    got = read_exr(_write_exr(tmp_path / "uint.exr", {"n": counts}, formats=("uint",)))
    assert got["n"].dtype == np.uint32
    np.testing.assert_array_equal(got["n"], counts)


def test_uint_channel_beside_float_channels_is_not_normalised(tmp_path):
    """A float buffer of 0 and 1 is stored as uint 0 and 2**32 - 1 (OpenImageIO normalises on
    write); read back it must be those integers, not 1.0."""
    flag = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]], dtype=np.float32)
    depth = _floats((2, 3), 6)
    got = read_exr(_write_exr(tmp_path / "mixed.exr", {"Z": depth, "n": flag}, formats=("float", "uint")))
    _assert_bitwise_equal(got["Z"], depth)
    assert got["n"].dtype == np.uint32
    np.testing.assert_array_equal(got["n"], np.where(flag > 0, 2**32 - 1, 0).astype(np.uint32))


@pytest.mark.parametrize("compression, tile", [("zip", None), ("piz", None), ("none", (16, 16)), ("zip", (8, 32))])
def test_compressed_and_tiled_files_read_exactly(tmp_path, compression, tile):
    planes = {"R": _floats((37, 53), 7), "V": _floats((37, 53), 8)}
    path = _write_exr(tmp_path / "packed.exr", planes, compression=compression, tile=tile)
    got = read_exr(path)
    for name, expected in planes.items():
        _assert_bitwise_equal(got[name], expected)


def test_a_multipart_file_gives_its_first_part(tmp_path):
    path = str(tmp_path / "parts.exr")
    first, second = oiio.ImageSpec(4, 3, 1, oiio.FLOAT), oiio.ImageSpec(4, 3, 1, oiio.FLOAT)  # one display window
    first.channelnames, second.channelnames = ("V",), ("Z",)
    out = oiio.ImageOutput.create(path)
    assert out.open(path, (first, second)), out.geterror()
    assert out.write_image(np.full((3, 4, 1), 2.5, np.float32)), out.geterror()
    assert out.open(path, second, "AppendSubimage"), out.geterror()
    assert out.write_image(np.full((3, 4, 1), 9.0, np.float32)), out.geterror()
    out.close()
    got = read_exr(path)
    assert list(got) == ["V"] and got["V"].shape == (3, 4) and np.all(got["V"] == 2.5)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothing\.exr: no such EXR file"):
        read_exr(tmp_path / "nothing.exr")


def test_junk_bytes_are_not_an_exr(tmp_path):
    path = tmp_path / "junk.exr"
    path.write_bytes(b"\x76\x2f\x31\x01 truncated header")
    with pytest.raises(ValueError, match=r"junk\.exr: not a readable OpenEXR file"):
        read_exr(path)


def test_another_image_format_under_an_exr_name_is_refused(tmp_path):
    from PIL import Image

    path = tmp_path / "photo.exr"
    Image.new("RGB", (4, 3)).save(path, format="PNG")
    with pytest.raises(ValueError, match=r"photo\.exr: not an OpenEXR file \(OpenImageIO reads it as png\)"):
        read_exr(path)
