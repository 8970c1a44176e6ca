"""Bad and unusual background inputs are converted, or skipped and counted (synthgen.scene.backgrounds).

Every image is made here, in tmp_path: broken files from random bytes or cut-off valid
ones, huge ones written so that they compress to a few MB and are never held decoded.
"""

from __future__ import annotations

import io
import logging
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import synthgen.scene.backgrounds as backgrounds
from synthgen.scene.backgrounds import (
    MAX_PHOTO_PIXELS,
    MIN_PHOTO_SIDE,
    BackgroundError,
    BackgroundLibrary,
    read_rgb,
)
from synthgen.scene.spec import BackgroundSpec

HUGE = 20000  # pixels a side: 1.2 GB as decoded RGB


def write_photo(path: Path, size=(60, 40), seed=0) -> Path:
    """A small random RGB photo (format from the suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.random.default_rng(seed).integers(20, 255, (size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(arr).save(path)
    return path


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def write_huge_png(path: Path, side: int = HUGE) -> Path:
    """A valid black side x side 1-bit PNG, deflated 1000 rows at a time (about 200 KB)."""
    rows = (b"\x00" + bytes(-(-side // 8))) * 1000  # filter byte + packed bits, 1000 rows
    deflate = zlib.compressobj(1)
    idat = b"".join(deflate.compress(rows) for _ in range(side // 1000)) + deflate.flush()
    header = struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0)  # 1-bit grayscale
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", header) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")
    )
    return path


def write_huge_jpeg(path: Path, side: int = HUGE) -> Path:
    """A valid flat grey (128) side x side baseline JPEG (about 4.7 MB).

    PIL encodes a 16x16 grey-128 image; all its DCT coefficients are 0, so each 8x8 block
    is the same 6 bits and four blocks the same 3 bytes. The frame header gets the new
    size and the scan the repeated bytes.
    """
    buffer = io.BytesIO()
    Image.new("L", (16, 16), 128).save(buffer, "JPEG")
    small = buffer.getvalue()
    sos = small.index(b"\xff\xda")
    scan_start = sos + 2 + struct.unpack(">H", small[sos + 2 : sos + 4])[0]
    four_blocks = small[scan_start:-2]
    assert four_blocks == b"\x28\xa2\x8a", "PIL's encoder changed; this helper needs another way"
    header = bytearray(small[:scan_start])
    sof = header.index(b"\xff\xc0")
    header[sof + 5 : sof + 9] = struct.pack(">HH", side, side)
    path.write_bytes(bytes(header) + four_blocks * ((side // 8) ** 2 // 4) + b"\xff\xd9")
    return path


def library_with(tmp_path: Path, name: str, write) -> BackgroundLibrary:
    """A library of tmp_path/photos holding one good photo and `name`, made by write(path)."""
    folder = tmp_path / "photos"
    write_photo(folder / "good.png")
    write(folder / name)
    return BackgroundLibrary(folder)


# --------------------------------------------------------------------------- empty


def test_empty_folder_is_an_error_before_rendering_naming_the_folder_and_the_fix(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: no background images found .*set background\.source"):
        BackgroundLibrary(tmp_path / "empty")


def test_folder_with_no_usable_image_is_an_error_counting_the_reasons(tmp_path):
    (tmp_path / "broken.jpg").write_bytes(np.random.default_rng(0).bytes(3000))
    Image.new("RGB", (8, 8)).save(tmp_path / "tiny.png")
    with pytest.raises(ValueError, match=r"none of the 2 background images is usable \(1 unreadable, 1 too small"):
        BackgroundLibrary(tmp_path)


@pytest.fixture
def voc_root(tmp_path: Path) -> Path:
    """tmp/VOCdevkit/VOC2012 with 2 JPEGs and a train list naming them and 2 ids without an image."""
    year = tmp_path / "VOCdevkit" / "VOC2012"
    for i, name in enumerate(["2008_000001", "2008_000002"]):
        write_photo(year / "JPEGImages" / f"{name}.jpg", seed=i)
    main = year / "ImageSets" / "Main"
    main.mkdir(parents=True)
    (main / "train.txt").write_text("2008_000001\n2099_000008\n2008_000002\n2099_000009\n")
    return tmp_path


def test_image_set_ids_without_an_image_are_skipped_counted_and_named_in_one_warning(voc_root, caplog):
    with caplog.at_level(logging.WARNING, logger="synthgen.scene.backgrounds"):
        library = BackgroundLibrary(voc_root, image_set="train")
    assert [Path(p).stem for p in library.photos] == ["2008_000001", "2008_000002"]
    assert [Path(p).name for p in library.skipped["missing"]] == ["2099_000008.jpg", "2099_000009.jpg"]
    assert library.found == 4
    assert len(caplog.records) == 1
    assert "2 missing" in caplog.text and "2099_000008.jpg" in caplog.text and "2099_000009.jpg" in caplog.text


def test_image_set_with_every_id_missing_is_an_error(voc_root):
    (voc_root / "VOCdevkit/VOC2012/ImageSets/Main/gone.txt").write_text("2099_000008\n")
    with pytest.raises(ValueError, match=r"none of the 1 background images is usable \(1 missing; first: .*2099"):
        BackgroundLibrary(voc_root, image_set="gone")


# --------------------------------------------------------------------------- broken files


def test_random_bytes_named_jpg_are_skipped_as_unreadable_at_construction(tmp_path):
    library = library_with(tmp_path, "noise.jpg", lambda p: p.write_bytes(np.random.default_rng(1).bytes(5000)))
    assert [Path(p).name for p in library.photos] == ["good.png"]
    assert [Path(p).name for p in library.skipped["unreadable"]] == ["noise.jpg"]


def test_png_cut_in_half_is_skipped_as_unreadable_at_construction(tmp_path):
    def write_cut_png(path):
        write_photo(path, (200, 150))
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])

    library = library_with(tmp_path, "cut.png", write_cut_png)
    assert [Path(p).name for p in library.skipped["unreadable"]] == ["cut.png"]
    with pytest.raises(BackgroundError, match=r"cut\.png"):
        read_rgb(tmp_path / "photos" / "cut.png")


def test_jpeg_cut_in_half_is_skipped_as_unreadable_at_construction(tmp_path):
    def write_cut_jpeg(path):
        write_photo(path, (200, 150))
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])

    library = library_with(tmp_path, "cut.jpg", write_cut_jpeg)
    assert [Path(p).name for p in library.skipped["unreadable"]] == ["cut.jpg"]


def test_jpeg_with_data_after_its_end_marker_is_kept(tmp_path):
    def write_trailing_jpeg(path):
        write_photo(path)
        path.write_bytes(path.read_bytes() + b"camera maker's trailer")

    library = library_with(tmp_path, "trailer.jpg", write_trailing_jpeg)
    assert library.skipped == {} and len(library) == 2


# --------------------------------------------------------------------------- conversions


def test_grayscale_jpeg_becomes_three_equal_channels_of_the_same_values(tmp_path):
    Image.new("L", (40, 30), 77).save(tmp_path / "gray.jpg")
    rgb = read_rgb(tmp_path / "gray.jpg")
    assert rgb.shape == (30, 40, 3) and rgb.dtype == np.uint8
    assert np.abs(rgb.astype(int) - 77).max() <= 1


def test_cmyk_jpeg_is_converted_to_its_rgb_colour_and_kept(tmp_path):
    library = library_with(tmp_path, "red.jpg", lambda p: Image.new("CMYK", (40, 30), (0, 255, 255, 0)).save(p))
    assert Image.open(tmp_path / "photos" / "red.jpg").mode == "CMYK" and len(library) == 2
    rgb = read_rgb(tmp_path / "photos" / "red.jpg")
    assert rgb.shape == (30, 40, 3)
    assert np.abs(rgb.reshape(-1, 3).astype(int) - [255, 0, 0]).max() <= 3  # red, not cyan-ish raw CMYK bytes


@pytest.mark.parametrize("value", [0, 300, 40000, 65535])
def test_16_bit_grayscale_png_is_scaled_to_8_bits_not_clipped(tmp_path, value):
    Image.fromarray(np.full((20, 30), value, np.uint16)).save(tmp_path / "g16.png")
    rgb = read_rgb(tmp_path / "g16.png")
    assert rgb.shape == (20, 30, 3) and rgb.dtype == np.uint8
    assert int(rgb[0, 0, 0]) == round(value / 257)


def test_16_bit_rgb_png_is_scaled_to_8_bits_not_clipped(tmp_path):
    import cv2  # PIL cannot write 16-bit RGB PNGs; OpenCV writes BGR

    values = np.array([65535, 40000, 300], np.uint16)
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.broadcast_to(values[::-1], (20, 30, 3)).copy())
    rgb = read_rgb(tmp_path / "rgb16.png")
    assert rgb.shape == (20, 30, 3) and rgb.dtype == np.uint8
    assert np.abs(rgb[0, 0].astype(int) - values / 257).max() <= 1  # 40000 -> ~156, not 255


def test_png_with_alpha_is_composited_over_mid_grey(tmp_path):
    rgba = np.zeros((20, 30, 4), np.uint8)
    rgba[:, :15] = [200, 40, 10, 255]  # opaque left half
    rgba[:, 15:] = [200, 40, 10, 0]  # transparent right half
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    rgb = read_rgb(tmp_path / "alpha.png")
    assert rgb.shape == (20, 30, 3)
    assert (rgb[:, :15] == [200, 40, 10]).all() and (rgb[:, 15:] == 128).all()


# --------------------------------------------------------------------------- sizes


def test_tiny_photo_is_skipped_as_too_small_and_the_smallest_allowed_is_kept(tmp_path):
    folder = tmp_path / "photos"
    write_photo(folder / "tiny.png", (8, 8))
    write_photo(folder / "least.png", (MIN_PHOTO_SIDE, MIN_PHOTO_SIDE))
    library = BackgroundLibrary(folder)
    assert [Path(p).name for p in library.photos] == ["least.png"]
    assert [Path(p).name for p in library.skipped["too small"]] == ["tiny.png"]


def test_huge_jpeg_is_kept_and_decoded_reduced_within_the_pixel_budget(tmp_path):
    library = library_with(tmp_path, "huge.jpg", write_huge_jpeg)
    assert library.skipped == {} and len(library) == 2
    rgb = read_rgb(tmp_path / "photos" / "huge.jpg")  # `load` decodes through read_rgb
    assert rgb.shape[0] * rgb.shape[1] <= MAX_PHOTO_PIXELS
    assert rgb.shape == (HUGE // 4, HUGE // 4, 3)  # the least reduction that fits: detail is kept
    assert 127 <= rgb.min() and rgb.max() <= 129


@pytest.mark.parametrize("progressive", [False, True])
def test_jpeg_over_the_pixel_budget_decodes_reduced_unless_progressive(tmp_path, progressive):
    write_photo(tmp_path / "p.jpg", (200, 120))
    Image.open(tmp_path / "p.jpg").save(tmp_path / "p.jpg", progressive=progressive)
    if progressive:  # libjpeg holds a progressive JPEG's coefficients at full size whatever the scale
        with pytest.raises(BackgroundError, match=r"p\.jpg.*200x120 is over 10000 pixels"):
            read_rgb(tmp_path / "p.jpg", max_pixels=10_000)
    else:
        assert read_rgb(tmp_path / "p.jpg", max_pixels=10_000).shape == (120 // 2, 200 // 2, 3)


def test_huge_png_is_skipped_as_too_large_without_decoding_it(tmp_path):
    library = library_with(tmp_path, "huge.png", write_huge_png)
    assert [Path(p).name for p in library.skipped["too large"]] == ["huge.png"]
    with pytest.raises(BackgroundError, match=r"huge\.png.*20000x20000 is over .* pixels"):
        read_rgb(tmp_path / "photos" / "huge.png")


def test_decoded_photo_cache_is_bounded_in_bytes(tmp_path, monkeypatch):
    write_photo(tmp_path / "a.png", (100, 100))
    write_photo(tmp_path / "b.png", (100, 100))
    library = BackgroundLibrary(tmp_path)
    monkeypatch.setattr(backgrounds, "_DECODED_CACHE_BYTES", 100 * 100 * 3 + 1)  # room for one
    for path in library.photos:
        library.load(BackgroundSpec("photo", path, 0), 16, 16)
    assert list(library._decoded) == [library.photos[1]]


# --------------------------------------------------------------------------- reporting


def test_skips_are_summarised_in_one_line_and_logged_once(tmp_path, caplog):
    folder = tmp_path / "photos"
    write_photo(folder / "good.png")
    for i in range(5):
        (folder / "sub" / f"bad{i}.jpg").parent.mkdir(parents=True, exist_ok=True)
        (folder / "sub" / f"bad{i}.jpg").write_bytes(b"not an image")
    write_photo(folder / "tiny.png", (8, 8))
    with caplog.at_level(logging.WARNING, logger="synthgen.scene.backgrounds"):
        library = BackgroundLibrary(folder)
    summary = library.skip_summary()
    assert summary == (
        f"backgrounds {folder}: skipped 6 of 7 images: "
        "5 unreadable (sub/bad0.jpg, sub/bad1.jpg, sub/bad2.jpg, +2 more), 1 too small (tiny.png)"
    )
    assert [r.getMessage() for r in caplog.records] == [summary]


def test_nothing_skipped_gives_an_empty_summary_and_no_warning(tmp_path, caplog):
    write_photo(tmp_path / "a.png")
    with caplog.at_level(logging.WARNING, logger="synthgen.scene.backgrounds"):
        library = BackgroundLibrary(tmp_path)
    assert library.skip_summary() == "" and library.skipped == {} and not caplog.records


def test_photo_failing_at_load_is_counted_once_and_not_decoded_again(tmp_path, caplog, monkeypatch):
    write_photo(tmp_path / "a.png")
    bad = write_photo(tmp_path / "b.jpg")
    library = BackgroundLibrary(tmp_path)
    bad.write_bytes(b"\xff\xd8\xff\xe0 replaced after the check")
    spec = BackgroundSpec("photo", str(bad), 4)
    with caplog.at_level(logging.WARNING, logger="synthgen.scene.backgrounds"):
        assert library.load_or_fallback(spec, 32, 24)[1]
        monkeypatch.setattr(backgrounds, "read_rgb", lambda *a: pytest.fail("decoded a known-bad photo again"))
        image, skipped = library.load_or_fallback(spec, 32, 24)
    assert skipped and image.shape == (24, 32, 3)
    assert library.skipped == {"failed to load": [str(bad)]} and len(caplog.records) == 1
    assert "1 failed to load (b.jpg)" in library.skip_summary()
    assert str(bad) in library.photos  # kept, so `choose` draws the same specs as before
