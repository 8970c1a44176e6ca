"""Background images: PASCAL-VOC folders, plain image folders, embedded photos, procedural textures.

A BackgroundLibrary lists the photos of one source; `choose` draws a BackgroundSpec
(plain data, recorded with the sample) and `load` turns a spec into an (H, W, 3) uint8
sRGB image, deterministically from the spec alone: the same spec always gives the same
pixels. Photos are scaled to cover the image (aspect kept), optionally zoomed in, and
cropped at a seeded offset; procedural textures are drawn from the spec's seed.

Sources:
    "builtin": the real photographs shipped inside scikit-image's wheel (only files
        present on disk; nothing is downloaded) plus procedural textures.
    a VOC folder: ``VOCdevkit/VOC20xx/JPEGImages/*.jpg``, given as the folder holding
        VOCdevkit, as VOCdevkit itself or as one VOC20xx folder. With `image_set`, only
        the ids listed in ``VOC20xx/ImageSets/Main/<image_set>.txt`` are used.
    any other folder: every .jpg/.jpeg/.png/.bmp/.webp below it, recursively, sorted.

Bad inputs are skipped and counted, never a crash in compositing. A folder library checks
every file's header when it is built (no pixels decoded) and leaves out, by reason:
    "missing": listed in the image set, but no such file;
    "unreadable": not an image, a corrupt header, a truncated PNG (chunk CRCs), or a JPEG
        without its end marker that then fails to decode;
    "too small": shorter side under MIN_PHOTO_SIDE;
    "too large": over MAX_PHOTO_PIXELS and not a baseline JPEG (which is decoded reduced).
What slips through fails in `load_or_fallback`, which draws a procedural texture instead
("failed to load"). `BackgroundLibrary.skipped` maps each reason to its paths and
`skip_summary` says it in one line. A folder with no usable photo is an error at construction.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps

from synthgen.core.colour import hsv_to_rgb, quantise, spread_channels
from synthgen.scene.spec import BackgroundSpec

_DECODED_CACHE_SIZE = 32  # decoded photos kept per library (first in, first out) ...
_DECODED_CACHE_BYTES = 512 * 2**20  # ... and at most this many bytes of them

__all__ = [
    "BUILTIN_PHOTOS",
    "IMAGE_SUFFIXES",
    "MAX_PHOTO_PIXELS",
    "MIN_PHOTO_SIDE",
    "PROCEDURAL_KINDS",
    "SKIP_REASONS",
    "BackgroundError",
    "BackgroundLibrary",
    "builtin_photo_paths",
    "cover_crop",
    "find_images",
    "find_voc_images",
    "procedural_texture",
    "read_rgb",
]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")

# Real photographs in scikit-image's wheel (skimage/data). Diagrams, microscopy, text and
# synthetic test charts are left out: they are not plausible scene backgrounds.
BUILTIN_PHOTOS = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "chelsea.png",
    "coffee.png",
    "coins.png",
    "grass.png",
    "gravel.png",
    "motorcycle_left.png",
    "motorcycle_right.png",
    "rocket.jpg",
)

PROCEDURAL_KINDS = ("noise", "stripes", "checker", "clutter", "wood", "marble")

_SEED_BOUND = 2**31  # seeds drawn by `choose` are in [0, 2**31)

# Photos with a shorter side under this many pixels are skipped, not upscaled: at that size
# they are icons, thumbnails or placeholders, and scaled to cover a render they would be a few
# flat blocks, which teach nothing a procedural texture would not and hide a broken input.
MIN_PHOTO_SIDE = 16

# Most pixels a photo is decoded to (RGB: 3 bytes each, so 120 MB). Larger baseline JPEGs are
# decoded at 1/2, 1/4 or 1/8 scale by libjpeg (PIL draft mode), never at full size; larger
# images of other formats, and progressive JPEGs (libjpeg buffers every coefficient of those,
# about 2 bytes a pixel whatever the scale), are skipped as "too large".
MAX_PHOTO_PIXELS = 40_000_000

# Why a photo was left out; the keys of BackgroundLibrary.skipped, in the order summaries use.
SKIP_REASONS = ("missing", "unreadable", "too small", "too large", "failed to load")
_JPEG_FORMATS = ("JPEG", "MPO")  # PIL's names for JPEG files
_SUMMARY_NAMES = 3  # file names quoted per reason in a one-line summary


class BackgroundError(RuntimeError):
    """A background image that cannot be read or decoded; the message names the file."""

    def __init__(self, path: str | Path, reason: str):
        self.path = str(path)
        super().__init__(f"{path}: cannot read background image ({reason})")


# --------------------------------------------------------------------------- sources


def builtin_photo_paths() -> list[Path]:
    """The BUILTIN_PHOTOS present in the installed scikit-image's data folder (no download)."""
    import skimage

    folder = Path(skimage.__file__).parent / "data"
    return [folder / name for name in BUILTIN_PHOTOS if (folder / name).is_file()]


def find_images(folder: str | Path) -> list[Path]:
    """Every image file (IMAGE_SUFFIXES, any case) below `folder`, recursively, sorted.

    Hidden files and folders (names starting with ".", e.g. macOS "._x.jpg") are skipped.
    Sorted by path relative to `folder`, so the order does not depend on the file system.
    """
    folder = Path(folder)
    found = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        for name in files:
            if not name.startswith(".") and name.lower().endswith(IMAGE_SUFFIXES):
                found.append(Path(root) / name)
    return sorted(found, key=lambda p: p.relative_to(folder).as_posix())


def _voc_year_folders(folder: Path) -> list[Path]:
    """VOC20xx-style folders (holding JPEGImages/) for `folder`, or [] if not a VOC layout."""
    if (folder / "JPEGImages").is_dir():
        return [folder]
    for base in (folder, folder / "VOCdevkit"):
        if base.is_dir():
            years = sorted(p for p in base.iterdir() if p.is_dir() and (p / "JPEGImages").is_dir())
            if years:
                return years
    return []


def _read_image_set(list_file: Path) -> list[str]:
    """Image ids of a VOC ImageSets/Main list.

    A plain list ("train.txt") has one id a line. A per-class list ("cat_train.txt") has
    "id flag" lines, flag -1 (object absent), 0 (difficult) or 1 (present): ids flagged
    -1 are left out, so "cat_train" means the images with a cat.
    """
    ids = []
    for line in list_file.read_text().splitlines():
        parts = line.split()
        if not parts or (len(parts) > 1 and parts[1] == "-1"):
            continue
        ids.append(parts[0])
    return ids


def find_voc_images(folder: str | Path, image_set: str | None = None) -> list[Path] | None:
    """The JPEGImages of a VOC layout, optionally restricted to an ImageSets/Main list.

    Args:
        folder: the folder holding VOCdevkit, VOCdevkit itself, or one VOC20xx folder.
        image_set: list name (e.g. "train", "val", "cat_trainval"), or None for all images.

    Returns:
        Image paths (all images sorted, or the listed ids in list order), or None when
        `folder` is not a VOC layout. Listed ids are not checked against the disk:
        BackgroundLibrary skips and counts the ones without an image ("missing").

    Raises:
        ValueError: when the list file does not exist.
    """
    years = _voc_year_folders(Path(folder))
    if not years:
        return None
    paths: list[Path] = []
    for year in years:
        images = year / "JPEGImages"
        if image_set is None:
            paths += sorted(
                p
                for p in images.iterdir()
                if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES
            )
            continue
        list_file = year / "ImageSets" / "Main" / f"{image_set}.txt"
        if not list_file.is_file():
            available = sorted(p.stem for p in (year / "ImageSets" / "Main").glob("*.txt"))
            hint = f"available: {', '.join(available[:12])}" if available else "no lists there"
            raise ValueError(f"{list_file}: no such image-set list (background.image_set: {image_set!r}; {hint})")
        paths += [images / f"{image_id}.jpg" for image_id in _read_image_set(list_file)]
    return paths


# --------------------------------------------------------------------------- photos


@contextlib.contextmanager
def _own_pixel_budget() -> Iterator[None]:
    """Turn PIL's decompression-bomb check off while a photo is opened and decoded.

    PIL checks in Image.open, before draft() can shrink a JPEG's decode, so a 20000x20000
    JPEG would be refused although it decodes to 5000x5000. MAX_PHOTO_PIXELS replaces the
    check, from the header and before any pixel is decoded. The setting is process-wide;
    synthgen opens images from one thread per process (workers are processes).
    """
    saved = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        yield
    finally:
        Image.MAX_IMAGE_PIXELS = saved


def _decode_scale(im: Image.Image, max_pixels: int) -> int | None:
    """1, 2, 4 or 8: the least reduction that brings `im` within `max_pixels`; None if none can.

    Only baseline JPEGs decode reduced (libjpeg's DCT scaling, output ceil(size / scale));
    MPO is the JPEG variant some cameras write.
    """
    width, height = im.size
    if width * height <= max_pixels:
        return 1
    if im.format not in _JPEG_FORMATS or im.info.get("progressive"):
        return None
    for scale in (2, 4, 8):
        if -(-width // scale) * -(-height // scale) <= max_pixels:
            return scale
    return None


def read_rgb(path: str | Path, max_pixels: int = MAX_PHOTO_PIXELS) -> np.ndarray:
    """Decode an image file to (h, w, 3) uint8 RGB, never to more than `max_pixels` pixels.

    EXIF orientation is applied. Grayscale becomes three equal channels, palettes are
    expanded, 16-bit images are scaled to 8 bits (65535 -> 255, not clipped), CMYK is
    converted with PIL's profile-less formula (R = 255 - C, darkened by K), and
    transparent parts (RGBA, LA, palette transparency) are composited over mid-grey. A
    baseline JPEG over `max_pixels` is decoded at 1/2, 1/4 or 1/8 scale (so memory stays
    bounded); any other image over it is refused before decoding.

    Raises:
        BackgroundError: naming the file when it is missing, unreadable, corrupt, or too
            large to decode within `max_pixels`.
    """
    try:
        with _own_pixel_budget(), Image.open(path) as im:
            scale = _decode_scale(im, max_pixels)
            if scale is None:
                kind = "progressive JPEG" if im.info.get("progressive") else im.format
                raise BackgroundError(
                    path,
                    f"{im.width}x{im.height} is over {max_pixels} pixels and cannot be decoded reduced "
                    f"(only baseline JPEGs can; this is a {kind}); downscale it or save it as a baseline JPEG",
                )
            if scale > 1:
                im.draft(None, (im.width // scale, im.height // scale))
                if im.width * im.height > max_pixels:  # draft() declined (e.g. an unusual JPEG)
                    raise BackgroundError(path, f"{im.width}x{im.height} could not be decoded reduced")
            im.load()  # decode now: truncated or corrupt data fails here, not later
            im = ImageOps.exif_transpose(im)
            if im.mode in ("I", "I;16", "I;16B", "I;16L", "I;16N", "F"):
                arr = np.asarray(im, dtype=np.float64)
                if im.mode.startswith("I;16") or arr.max() > 255:  # 16-bit (a 32-bit "I" may hold 8-bit data)
                    arr = arr / 257.0
                gray = np.clip(np.rint(arr), 0, 255).astype(np.uint8)
                return np.repeat(gray[..., None], 3, axis=2)
            if im.mode == "P" and "transparency" in im.info:
                im = im.convert("RGBA")
            if im.mode in ("RGBA", "LA", "PA", "RGBa", "La"):
                im = im.convert("RGBA")
                grey = Image.new("RGBA", im.size, (128, 128, 128, 255))
                im = Image.alpha_composite(grey, im)
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        # PIL raises OSError (incl. UnidentifiedImageError) for unreadable or truncated
        # files, and occasionally ValueError/SyntaxError from a broken header.
        raise BackgroundError(path, f"{type(exc).__name__}: {exc}") from exc
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise BackgroundError(path, f"decoded to an unusable array of shape {rgb.shape}")
    return np.ascontiguousarray(rgb)


def _check_photo(path: str | Path, max_pixels: int = MAX_PHOTO_PIXELS) -> str | None:
    """Why `path` cannot serve as a background (one of SKIP_REASONS), or None if it looks usable.

    Reads the header only: the size, and for a PNG every chunk's CRC (no inflating), so a
    truncated or damaged PNG is caught. A JPEG that does not end with its EOI marker (cut
    short, or trailing data after it) is decoded in full to decide, which is rare.
    """
    try:
        with open(path, "rb") as fh, _own_pixel_budget(), Image.open(fh) as im:
            size, fmt = im.size, im.format
            scale = _decode_scale(im, max_pixels)
            if fmt == "PNG":
                im.verify()
            elif fmt in _JPEG_FORMATS:
                fh.seek(-2, os.SEEK_END)
                ends_with_eoi = fh.read(2) == b"\xff\xd9"
    except FileNotFoundError:
        return "missing"
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return "unreadable"  # the same PIL errors read_rgb turns into a BackgroundError
    if min(size) < MIN_PHOTO_SIDE:
        return "too small"
    if scale is None:
        return "too large"
    if fmt in _JPEG_FORMATS and not ends_with_eoi:
        try:
            read_rgb(path, max_pixels)
        except BackgroundError:
            return "unreadable"
    return None


def cover_crop(
    image: np.ndarray, width: int, height: int, rng: np.random.Generator, max_zoom: float = 1.0
) -> np.ndarray:
    """Scale `image` to cover (width, height) keeping its aspect, then crop at a random offset.

    Args:
        image: (h, w, 3) uint8.
        width, height: output size, pixels.
        rng: draws the zoom (uniform in [1, max_zoom]) and the crop offset.
        max_zoom: extra magnification beyond "just covers" (1.0 = none).

    Returns:
        (height, width, 3) uint8; every output pixel comes from the image (no borders).
    """
    h0, w0 = image.shape[:2]
    zoom = float(rng.uniform(1.0, max_zoom)) if max_zoom > 1.0 else 1.0
    scale = max(width / w0, height / h0) * zoom
    crop_w, crop_h = min(width / scale, w0), min(height / scale, h0)  # source pixels
    x0 = float(rng.uniform(0.0, w0 - crop_w)) if w0 > crop_w else 0.0
    y0 = float(rng.uniform(0.0, h0 - crop_h)) if h0 > crop_h else 0.0
    # PIL's resize with a box crops and resamples in one step, antialiased when shrinking.
    out = Image.fromarray(image).resize(
        (width, height), Image.Resampling.BICUBIC, box=(x0, y0, x0 + crop_w, y0 + crop_h)
    )
    return np.asarray(out, dtype=np.uint8)


# --------------------------------------------------------------------------- procedural


def _random_colours(
    rng: np.random.Generator,
    count: int,
    sat: tuple[float, float] = (0.15, 0.9),
    val: tuple[float, float] = (0.15, 0.95),
    hue: tuple[float, float] = (0.0, 1.0),
) -> np.ndarray:
    """(count, 3) float32 sRGB colours in [0, 1], drawn in HSV (hue in turns, core.colour.hsv_to_rgb)."""
    h, s, v = rng.uniform(*hue, count), rng.uniform(*sat, count), rng.uniform(*val, count)
    return hsv_to_rgb(np.stack([h, s, v], axis=1))


def _fbm(rng: np.random.Generator, height: int, width: int, cells: float, octaves: int = 5) -> np.ndarray:
    """(height, width) float32 multi-octave value noise in [0, 1].

    Octave k is a random grid with cells * 2**k cells across the longer side, upsampled
    bicubically; amplitudes halve per octave.
    """
    side = max(height, width)
    out = np.zeros((height, width), np.float32)
    amp = 1.0
    for k in range(octaves):
        n = cells * 2**k
        if n > side / 2:
            break
        gw, gh = max(2, round(n * width / side) + 2), max(2, round(n * height / side) + 2)
        grid = rng.random((gh, gw), dtype=np.float32)
        out += amp * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        amp *= 0.5
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / (hi - lo) if hi > lo else np.zeros_like(out)


def _coords(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (x, y), float32, in units of the shorter side, centred on the image."""
    s = float(min(height, width))
    x = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / s
    y = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / s
    return np.broadcast_to(x[None, :], (height, width)), np.broadcast_to(y[:, None], (height, width))


def _rotated(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates along and across a random direction (units of the shorter side)."""
    x, y = _coords(height, width)
    a = rng.uniform(0.0, np.pi)
    c, s = np.float32(np.cos(a)), np.float32(np.sin(a))
    return x * c + y * s, -x * s + y * c


def _lerp(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """c0 + (c1 - c0) t per pixel: c0 a (3,) colour or an (H, W, 3) image, c1 a (3,) colour, t (H, W)."""
    c0, c1 = np.asarray(c0, dtype=np.float32), np.asarray(c1, dtype=np.float32)
    if c0.ndim == 1:  # two colours: one affine transform of t
        return cv2.transform(np.ascontiguousarray(t, dtype=np.float32)[..., None], np.stack([c1 - c0, c0], axis=1))
    out = c1 - c0
    out *= spread_channels(t)
    out += c0
    return out


def _shaded(img: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """img (H, W, 3) times shade (H, W), in place."""
    img *= spread_channels(shade)
    return img


def _texture_noise(rng, height, width):
    c = _random_colours(rng, 3)
    n1 = _fbm(rng, height, width, rng.uniform(1.5, 6.0))
    n2 = _fbm(rng, height, width, rng.uniform(3.0, 12.0))
    return _lerp(_lerp(c[0], c[1], n1), c[2], 0.6 * n2)


def _texture_stripes(rng, height, width):
    along, _ = _rotated(rng, height, width)
    k = int(rng.integers(2, 5))
    colours = _random_colours(rng, k)
    period = rng.uniform(0.02, 0.15)
    index = np.floor(along / period + rng.uniform(0, k)).astype(np.int64) % k
    img = cv2.GaussianBlur(colours[index], (0, 0), 0.6)
    shade = 0.8 + 0.4 * _fbm(rng, height, width, rng.uniform(1.0, 4.0))
    return _shaded(img, shade)


def _texture_checker(rng, height, width):
    along, across = _rotated(rng, height, width)
    colours = _random_colours(rng, 2)
    cell = rng.uniform(0.03, 0.2)
    index = (np.floor(along / cell).astype(np.int64) + np.floor(across / cell).astype(np.int64)) % 2
    img = cv2.GaussianBlur(colours[index], (0, 0), 0.6)
    shade = 0.75 + 0.5 * _fbm(rng, height, width, rng.uniform(1.0, 3.0))
    return _shaded(img, shade)


def _texture_clutter(rng, height, width):
    """Overlapping random rectangles and ellipses, then blurred: a cluttered out-of-focus scene."""
    img = np.empty((height, width, 3), np.float32)
    img[:] = _random_colours(rng, 1)[0]
    side = min(height, width)
    for _ in range(int(rng.integers(25, 90))):
        colour = tuple(float(v) for v in _random_colours(rng, 1)[0])
        centre = rng.uniform((0, 0), (width, height))
        size = rng.uniform(0.03, 0.35, 2) * side
        angle = rng.uniform(0.0, 180.0)
        if rng.random() < 0.7:
            box = cv2.boxPoints(((float(centre[0]), float(centre[1])), (float(size[0]), float(size[1])), angle))
            cv2.fillConvexPoly(img, np.round(box * 16).astype(np.int32), colour, cv2.LINE_AA, shift=4)
        else:
            axes = (max(1, round(size[0] / 2)), max(1, round(size[1] / 2)))
            cv2.ellipse(img, (round(centre[0]), round(centre[1])), axes, angle, 0, 360, colour, -1, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 5.0) * side / 512)


def _texture_wood(rng, height, width):
    """Growth rings around a pith outside the image, warped by noise, with fine grain."""
    x, y = _coords(height, width)
    direction = rng.uniform(0, 2 * np.pi)
    dist = rng.uniform(0.8, 3.0)
    px, py = dist * np.cos(direction), dist * np.sin(direction)
    squash = rng.uniform(0.05, 0.4)  # rings elongated along the log's axis
    a = direction + np.pi / 2
    dx, dy = x - px, y - py
    along, across = dx * np.cos(a) + dy * np.sin(a), -dx * np.sin(a) + dy * np.cos(a)
    r = np.sqrt((along * squash) ** 2 + across**2)
    r = r + 0.06 * (_fbm(rng, height, width, rng.uniform(2.0, 5.0)) - 0.5)
    rings = r / np.float32(rng.uniform(0.03, 0.09))
    rings -= np.floor(rings)  # the fractional part: x mod 1, without numpy's slower float remainder
    profile = cv2.pow(rings, rng.uniform(2.0, 5.0))
    light = _random_colours(rng, 1, sat=(0.35, 0.6), val=(0.6, 0.9), hue=(0.06, 0.11))[0]
    dark = light * rng.uniform(0.45, 0.7)
    img = _lerp(light, dark, profile)
    grain = _fbm(rng, height, width, rng.uniform(20.0, 40.0), octaves=2)
    return _shaded(img, 0.92 + 0.16 * grain)


def _texture_marble(rng, height, width):
    """A light stone with dark veins: a sine of a turbulent coordinate, sharpened."""
    along, _ = _rotated(rng, height, width)
    turb = _fbm(rng, height, width, rng.uniform(1.5, 4.0))
    v = np.abs(np.sin((along * rng.uniform(1.0, 3.0) + turb * rng.uniform(2.0, 4.0)) * np.pi))
    veins = cv2.pow(np.float32(1.0) - v, rng.uniform(4.0, 12.0))
    base = _random_colours(rng, 1, sat=(0.0, 0.25), val=(0.7, 0.97))[0]
    vein = _random_colours(rng, 1, sat=(0.0, 0.5), val=(0.1, 0.45))[0]
    cloud = _fbm(rng, height, width, rng.uniform(2.0, 6.0))
    return _lerp(_lerp(np.zeros(3), base, 0.88 + 0.12 * cloud), vein, veins * np.float32(rng.uniform(0.6, 1.0)))


_TEXTURES = {
    "noise": _texture_noise,
    "stripes": _texture_stripes,
    "checker": _texture_checker,
    "clutter": _texture_clutter,
    "wood": _texture_wood,
    "marble": _texture_marble,
}


def procedural_texture(seed: int, width: int, height: int, kind: str | None = None) -> np.ndarray:
    """A distractor texture drawn from `seed`: (height, width, 3) uint8 sRGB.

    Args:
        seed: the texture's seed; the kind (unless given) and every parameter come from it.
        width, height: pixels.
        kind: one of PROCEDURAL_KINDS, or None to draw it from the seed.

    The same (seed, width, height, kind) always gives the same pixels. Patterns are
    sized relative to the shorter side, so they look alike at any resolution.
    """
    if kind is not None and kind not in _TEXTURES:
        raise ValueError(f"procedural background kind {kind!r} (expected one of {', '.join(PROCEDURAL_KINDS)})")
    if width < 1 or height < 1:
        raise ValueError(f"background size {width}x{height} (expected positive width and height)")
    rng = np.random.default_rng(seed)
    drawn = PROCEDURAL_KINDS[int(rng.integers(len(PROCEDURAL_KINDS)))]
    img = _TEXTURES[kind or drawn](rng, height, width)
    grain = np.empty(img.shape, np.float32)  # sensor-like grain, N(0, 0.008^2), from OpenCV's generator
    cv2.setRNGSeed(int(rng.integers(2**31)))
    cv2.randn(grain.reshape(height, -1), 0.0, 0.008)
    img = np.ascontiguousarray(img, dtype=np.float32)
    img += grain
    return quantise(img)


# --------------------------------------------------------------------------- library


class BackgroundLibrary:
    """The photos of one background source, and the procedural fallback.

    Attributes:
        source: "builtin" or the folder it was built from.
        image_set: the VOC image-set name used, or None.
        photos: the photo paths, in a fixed (sorted) order.
        max_zoom: photos are magnified by a random factor in [1, max_zoom] beyond "just covers".
        found: image files found in the source, usable or not.
        skipped: reason (one of SKIP_REASONS) -> paths left out for it, each path once:
            checked at construction, plus "failed to load" for photos that passed the
            check but failed in `load_or_fallback`. Those stay in `photos`, so `choose`
            draws the same specs; their loads fall back to a procedural texture.
    """

    def __init__(self, source: str | Path = "builtin", image_set: str | None = None, max_zoom: float = 1.5):
        """Find the photos of `source` and check each file's header (no pixels are decoded).

        Files that are missing, unreadable, too small or too large (see SKIP_REASONS) are
        left out of `photos`, recorded in `skipped` and logged in one warning. The builtin
        photos ship with scikit-image and are not checked.

        Raises:
            ValueError: the folder does not exist or holds no usable image; `image_set`
                names a list that does not exist, or is given for a folder that is not VOC.
        """
        if max_zoom < 1.0:
            raise ValueError(f"max_zoom {max_zoom} (expected >= 1)")
        self._decoded: dict[str, np.ndarray] = {}
        self._unloadable: set[str] = set()
        self.max_zoom = float(max_zoom)
        self.image_set = image_set
        self.skipped: dict[str, list[str]] = {}
        if str(source) == "builtin":
            if image_set is not None:
                raise ValueError(
                    f"background.image_set: {image_set!r} (image sets apply to VOC folders, not 'builtin')"
                )
            self.source = "builtin"
            self.photos = tuple(str(p) for p in builtin_photo_paths())
            self.found = len(self.photos)
            return
        folder = Path(source)
        self.source = str(folder)
        if not folder.is_dir():
            raise ValueError(
                f"{folder}: no such folder (expected 'builtin' or a folder of images, VOC layout or plain)"
            )
        voc = find_voc_images(folder, image_set)
        if voc is None and image_set is not None:
            raise ValueError(
                f"{folder}: background.image_set {image_set!r} given, but this is not a VOC layout "
                "(expected VOCdevkit/VOC20xx/JPEGImages and ImageSets/Main/<image_set>.txt)"
            )
        paths = voc if voc is not None else find_images(folder)
        if not paths:
            what = (
                f"the image set {image_set!r} is empty"
                if image_set
                else "expected a VOC layout (VOCdevkit/VOC20xx/JPEGImages/*.jpg) or image files "
                f"({', '.join(IMAGE_SUFFIXES)}) anywhere below it"
            )
            raise ValueError(
                f"{folder}: no background images found ({what}; add images there, "
                "or set background.source to another folder or 'builtin')"
            )
        self.found = len(paths)
        self.photos = self._usable(paths)
        if not self.photos:
            raise ValueError(
                f"{folder}: none of the {len(paths)} background images is usable ({self._skip_counts()}; "
                f"first: {next(iter(self.skipped.values()))[0]}); replace or remove them, "
                "or set background.source to another folder or 'builtin'"
            )
        if self.skipped:
            log.warning("%s", self.skip_summary())

    def _usable(self, paths: Sequence[str | Path]) -> tuple[str, ...]:
        """The paths that pass `_check_photo`; the others are recorded in `skipped`."""
        usable = []
        for path in paths:
            reason = _check_photo(path)
            if reason is None:
                usable.append(str(path))
            else:
                self.skipped.setdefault(reason, []).append(str(path))
        return tuple(usable)

    def _skip_counts(self) -> str:
        """The count per reason, in SKIP_REASONS order, e.g. "2 unreadable, 1 too small"."""
        return ", ".join(f"{len(self.skipped[r])} {r}" for r in SKIP_REASONS if self.skipped.get(r))

    def skip_summary(self) -> str:
        """One line saying which images were skipped and why; "" when none were.

        For example ``backgrounds data/voc: skipped 3 of 120 images: 2 unreadable (a.jpg,
        b/c.png), 1 missing (2008_000009.jpg)``. Names are relative to the source folder, at
        most a few per reason; `skipped` holds every path.
        """
        total = sum(len(paths) for paths in self.skipped.values())
        if not total:
            return ""
        parts = []
        for reason in SKIP_REASONS:
            paths = self.skipped.get(reason, [])
            if not paths:
                continue
            names = [self._short_name(p) for p in paths[:_SUMMARY_NAMES]]
            if len(paths) > _SUMMARY_NAMES:
                names.append(f"+{len(paths) - _SUMMARY_NAMES} more")
            parts.append(f"{len(paths)} {reason} ({', '.join(names)})")
        return f"backgrounds {self.source}: skipped {total} of {self.found} images: {', '.join(parts)}"

    def _short_name(self, path: str) -> str:
        """`path` relative to the source folder when it lies below it, else unchanged."""
        try:
            return Path(path).relative_to(self.source).as_posix()
        except ValueError:
            return path

    @classmethod
    def from_config(cls, config) -> BackgroundLibrary:
        """From a synthgen.scene.config.BackgroundConfig (source, image_set)."""
        return cls(config.source, config.image_set)

    def __len__(self) -> int:
        return len(self.photos)

    def __repr__(self) -> str:
        return f"BackgroundLibrary(source={self.source!r}, image_set={self.image_set!r}, photos={len(self.photos)})"

    def choose(self, rng: np.random.Generator, procedural_fraction: float) -> BackgroundSpec:
        """Draw a background: procedural with probability `procedural_fraction`, else a photo.

        Always draws the same three numbers from `rng` (choice, photo index, seed), so the
        rest of the caller's stream does not depend on the outcome. With no photos the
        background is always procedural.

        Returns:
            BackgroundSpec("photo", path, seed) or BackgroundSpec("procedural", None, seed).
        """
        if not 0.0 <= procedural_fraction <= 1.0:
            raise ValueError(f"procedural_fraction {procedural_fraction} (expected a number in [0, 1])")
        u = rng.random()
        index = int(rng.integers(max(len(self.photos), 1)))
        seed = int(rng.integers(_SEED_BOUND))
        if not self.photos or u < procedural_fraction:
            return BackgroundSpec(kind="procedural", path=None, seed=seed)
        return BackgroundSpec(kind="photo", path=self.photos[index], seed=seed)

    def load(self, spec: BackgroundSpec, width: int, height: int) -> np.ndarray:
        """The background for `spec`: (height, width, 3) uint8 sRGB, deterministic from the spec.

        "photo": read, scaled to cover, zoomed and cropped with offsets drawn from
        spec.seed; "procedural": procedural_texture(spec.seed); "none": black.

        Raises:
            BackgroundError: the photo cannot be read or decoded (names the file).
            ValueError: unknown kind, or a photo spec without a path.
        """
        if spec.kind == "procedural":
            return procedural_texture(spec.seed, width, height)
        if spec.kind == "none":
            return np.zeros((height, width, 3), np.uint8)
        if spec.kind != "photo":
            raise ValueError(f"background kind {spec.kind!r} (expected 'photo', 'procedural' or 'none')")
        if not spec.path:
            raise ValueError(f"background spec {spec} has kind 'photo' but no path")
        image = self._decoded.get(spec.path)
        if image is None:
            image = read_rgb(spec.path)
            cached = sum(im.nbytes for im in self._decoded.values())
            while self._decoded and (
                len(self._decoded) >= _DECODED_CACHE_SIZE or cached + image.nbytes > _DECODED_CACHE_BYTES
            ):
                cached -= self._decoded.pop(next(iter(self._decoded))).nbytes
            self._decoded[spec.path] = image
        return cover_crop(image, width, height, np.random.default_rng(spec.seed), self.max_zoom)

    def load_or_fallback(self, spec: BackgroundSpec, width: int, height: int) -> tuple[np.ndarray, bool]:
        """Like `load`, but an unreadable photo is replaced by procedural_texture(spec.seed).

        The first failure of a path is logged and recorded in `skipped["failed to load"]`,
        so it is reported, never a silent black image; later specs naming it fall back
        without trying to decode it again.

        Returns:
            (image, skipped): the (height, width, 3) uint8 background and whether the
            photo was replaced.
        """
        if spec.kind == "photo" and spec.path in self._unloadable:
            return procedural_texture(spec.seed, width, height), True
        try:
            return self.load(spec, width, height), False
        except BackgroundError as exc:
            self._unloadable.add(str(spec.path))
            self.skipped.setdefault("failed to load", []).append(str(spec.path))
            log.warning("%s; using a procedural background instead", exc)
            return procedural_texture(spec.seed, width, height), True
