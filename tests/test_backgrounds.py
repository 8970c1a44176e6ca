"""Background sources, photo loading and procedural textures (synthgen.scene.backgrounds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from synthgen.scene.backgrounds import (
    PROCEDURAL_KINDS,
    BackgroundError,
    BackgroundLibrary,
    cover_crop,
    procedural_texture,
    read_rgb,
)
from synthgen.scene.config import BackgroundConfig
from synthgen.scene.spec import BackgroundSpec


def write_photo(path: Path, size=(60, 40), mode="RGB", seed=0) -> Path:
    """A small random photo; every pixel nonzero so borders would show up as zeros."""
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    channels = {"RGB": 3, "RGBA": 4, "L": 1}[mode]
    arr = rng.integers(20, 255, (size[1], size[0], channels), dtype=np.uint8)
    Image.fromarray(arr.squeeze(-1) if channels == 1 else arr, mode).save(path)
    return path


@pytest.fixture
def voc_root(tmp_path: Path) -> Path:
    """tmp/VOCdevkit/VOC2012 with 3 JPEGs and ImageSets/Main/train.txt listing two of them."""
    year = tmp_path / "VOCdevkit" / "VOC2012"
    for i, name in enumerate(["2008_000001", "2008_000002", "2008_000003"]):
        write_photo(year / "JPEGImages" / f"{name}.jpg", seed=i)
    main = year / "ImageSets" / "Main"
    main.mkdir(parents=True)
    (main / "train.txt").write_text("2008_000001\n2008_000003\n")
    (main / "cat_train.txt").write_text("2008_000001 -1\n2008_000002  1\n2008_000003  0\n")
    return tmp_path


# --------------------------------------------------------------------------- sources


@pytest.mark.parametrize("where", ["", "VOCdevkit", "VOCdevkit/VOC2012"])
def test_voc_folder_is_found_from_its_root_devkit_or_year_folder(voc_root, where):
    library = BackgroundLibrary(voc_root / where)
    assert [Path(p).name for p in library.photos] == ["2008_000001.jpg", "2008_000002.jpg", "2008_000003.jpg"]


def test_voc_image_set_restricts_to_the_listed_ids(voc_root):
    library = BackgroundLibrary(voc_root, image_set="train")
    assert [Path(p).stem for p in library.photos] == ["2008_000001", "2008_000003"]
    cats = BackgroundLibrary(voc_root, image_set="cat_train")  # "-1" marks images without the class
    assert [Path(p).stem for p in cats.photos] == ["2008_000002", "2008_000003"]


def test_missing_image_set_names_the_list_file(voc_root):
    with pytest.raises(ValueError, match=r"ImageSets/Main/val\.txt"):
        BackgroundLibrary(voc_root, image_set="val")


def test_plain_folder_lists_images_recursively_sorted_and_ignores_other_files(tmp_path):
    write_photo(tmp_path / "b" / "z.png")
    write_photo(tmp_path / "a.JPG")
    write_photo(tmp_path / "b" / "c" / "y.bmp")
    write_photo(tmp_path / "w.webp")
    (tmp_path / "notes.txt").write_text("not an image")
    write_photo(tmp_path / ".hidden" / "x.png")
    library = BackgroundLibrary(tmp_path)
    assert [Path(p).relative_to(tmp_path).as_posix() for p in library.photos] == [
        "a.JPG",
        "b/c/y.bmp",
        "b/z.png",
        "w.webp",
    ]


def test_empty_folder_is_an_error_naming_the_folder_and_what_was_expected(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("")
    with pytest.raises(ValueError, match=r"empty: no background images found \(expected a VOC layout"):
        BackgroundLibrary(tmp_path / "empty")


def test_image_set_on_a_plain_folder_is_an_error(tmp_path):
    write_photo(tmp_path / "a.png")
    with pytest.raises(ValueError, match="not a VOC layout"):
        BackgroundLibrary(tmp_path, image_set="train")


def test_builtin_library_holds_existing_photos_from_the_scikit_image_wheel():
    library = BackgroundLibrary.from_config(BackgroundConfig())
    assert library.source == "builtin" and len(library) > 0
    assert all(Path(p).is_file() for p in library.photos)
    assert "astronaut.png" in {Path(p).name for p in library.photos}
    image = library.load(BackgroundSpec("photo", library.photos[0], 3), 96, 64)
    assert image.shape == (64, 96, 3) and image.dtype == np.uint8


# --------------------------------------------------------------------------- choose


def test_choose_is_deterministic_and_follows_the_procedural_fraction(voc_root):
    library = BackgroundLibrary(voc_root)
    a = [library.choose(np.random.default_rng(5), 0.3) for _ in range(3)]
    b = [library.choose(np.random.default_rng(5), 0.3) for _ in range(3)]
    assert a == b
    rng = np.random.default_rng(0)
    specs = [library.choose(rng, 0.3) for _ in range(2000)]
    assert sum(s.kind == "procedural" for s in specs) / len(specs) == pytest.approx(0.3, abs=0.04)
    assert {s.path for s in specs if s.kind == "photo"} == set(library.photos)
    assert all(library.choose(rng, 0.0).kind == "photo" for _ in range(50))
    assert all(library.choose(rng, 1.0).kind == "procedural" for _ in range(50))


# --------------------------------------------------------------------------- load


def test_photo_is_scaled_to_cover_and_cropped_without_borders(tmp_path):
    Image.new("RGB", (100, 30), (90, 140, 200)).save(tmp_path / "wide.png")
    library = BackgroundLibrary(tmp_path, max_zoom=1.0)
    for seed in range(5):
        image = library.load(BackgroundSpec("photo", library.photos[0], seed), 64, 48)
        assert image.shape == (48, 64, 3) and image.dtype == np.uint8
        assert (image == [90, 140, 200]).all()  # every pixel comes from the photo: no borders


def test_cover_crop_keeps_the_aspect_ratio():
    # Vertical stripes of period 10 px: after covering 200x50 -> 40x40 (scale 0.8) the period is 8 px.
    stripes = np.zeros((50, 200, 3), np.uint8)
    stripes[:, (np.arange(200) % 10) < 5] = 255
    out = cover_crop(stripes, 40, 40, np.random.default_rng(0))
    profile = out[:, :, 0].mean(axis=0) > 127
    rises = np.flatnonzero(profile[1:] & ~profile[:-1])
    assert np.diff(rises).mean() == pytest.approx(8.0, abs=0.5)
    assert out[:, :, 0].std(axis=0).max() < 1  # columns stay uniform: no vertical squash


def test_same_spec_gives_the_same_pixels_and_other_seeds_other_crops(tmp_path):
    write_photo(tmp_path / "p.png", (200, 150))
    library = BackgroundLibrary(tmp_path)
    spec = BackgroundSpec("photo", library.photos[0], 42)
    assert np.array_equal(library.load(spec, 80, 60), library.load(spec, 80, 60))
    other = library.load(BackgroundSpec("photo", library.photos[0], 43), 80, 60)
    assert not np.array_equal(library.load(spec, 80, 60), other)


@pytest.mark.parametrize("mode", ["L", "RGBA", "P", "I;16"])
def test_grayscale_alpha_palette_and_16_bit_photos_become_rgb(tmp_path, mode):
    path = tmp_path / "img.png"
    if mode == "P":
        write_photo(path)
        Image.open(path).convert("P", palette=Image.Palette.ADAPTIVE).save(path)
    elif mode == "I;16":
        Image.fromarray(np.full((20, 30), 40000, np.uint16)).save(path)
    else:
        write_photo(path, mode=mode)
    rgb = read_rgb(path)
    assert rgb.shape == ((20, 30, 3) if mode == "I;16" else (40, 60, 3))
    assert rgb.dtype == np.uint8
    if mode in ("L", "I;16"):
        assert np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 1], rgb[..., 2])
    if mode == "I;16":
        assert rgb[0, 0, 0] == round(40000 / 257)


def test_corrupt_jpeg_raises_background_error_naming_the_file(tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(np.random.default_rng(0).bytes(2000))
    write_photo(tmp_path / "ok.png")  # the library leaves broken.jpg out; `load` still reads any spec's path
    library = BackgroundLibrary(tmp_path)
    with pytest.raises(BackgroundError, match=r"broken\.jpg"):
        library.load(BackgroundSpec("photo", str(bad), 0), 32, 24)


def test_truncated_jpeg_raises_background_error(tmp_path):
    good = write_photo(tmp_path / "t.jpg", (200, 150))
    good.write_bytes(good.read_bytes()[:600])
    with pytest.raises(BackgroundError, match=r"t\.jpg"):
        read_rgb(good)


def test_unreadable_photo_falls_back_to_a_procedural_background_and_is_counted(tmp_path):
    bad = write_photo(tmp_path / "broken.jpg")
    write_photo(tmp_path / "ok.png")
    library = BackgroundLibrary(tmp_path)
    bad.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")  # broken after the construction-time check
    spec = BackgroundSpec("photo", str(bad), 9)
    image, skipped = library.load_or_fallback(spec, 48, 32)
    assert skipped and library.skipped == {"failed to load": [str(bad)]}
    assert image.shape == (32, 48, 3) and image.std() > 1  # a texture, not a black image
    assert np.array_equal(image, procedural_texture(9, 48, 32))
    _, skipped = library.load_or_fallback(BackgroundSpec("photo", library.photos[1], 0), 48, 32)
    assert not skipped and library.skipped == {"failed to load": [str(bad)]}


# --------------------------------------------------------------------------- procedural


@pytest.mark.parametrize("kind", PROCEDURAL_KINDS)
def test_procedural_textures_are_deterministic_and_not_flat(kind):
    a = procedural_texture(123, 96, 64, kind)
    assert a.shape == (64, 96, 3) and a.dtype == np.uint8
    assert np.array_equal(a, procedural_texture(123, 96, 64, kind))
    assert not np.array_equal(a, procedural_texture(124, 96, 64, kind))
    assert a.astype(float).std() > 4.0


def test_texture_blends_equal_the_broadcast_formulas():
    """The OpenCV routes of the texture helpers compute c0 + (c1 - c0) t and img * shade."""
    from synthgen.scene.backgrounds import _lerp, _shaded

    rng = np.random.default_rng(3)
    t = rng.random((17, 23), dtype=np.float32)
    c0, c1 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
    img = rng.random((17, 23, 3), dtype=np.float32)
    np.testing.assert_allclose(_lerp(c0, c1, t), c0 + (c1 - c0) * t[..., None], atol=1e-6)
    np.testing.assert_allclose(_lerp(img, c1, t), img + (c1 - img) * t[..., None], atol=1e-6)
    np.testing.assert_allclose(_shaded(img.copy(), t), img * t[..., None], atol=1e-7)
    assert _lerp(c0, c1, t).shape == _lerp(img, c1, t).shape == (17, 23, 3)


def test_procedural_spec_draws_its_kind_from_the_seed():
    library = BackgroundLibrary("builtin")
    images = [library.load(BackgroundSpec("procedural", None, s), 32, 32) for s in range(12)]
    assert np.array_equal(images[0], library.load(BackgroundSpec("procedural", None, 0), 32, 32))
    assert len({im.tobytes() for im in images}) == 12
    with pytest.raises(ValueError, match="expected one of"):
        procedural_texture(0, 8, 8, "plaid")
