"""Running a trained model on a user's own images: `python -m train predict`.

    python -m train predict --run RUN [--marn MARN_RUN --refine K] --camera CAMERA.json INPUT --out DIR

INPUT is an image, a folder of images (sorted by name: .png .jpg .jpeg .bmp .tif .tiff) or a video
file (every frame, through OpenCV). CAMERA.json holds the intrinsics in the BOP camera.json form
({"fx", "fy", "cx", "cy", "width", "height"}; a "cam_K" list of 9 numbers is taken too); every
frame must be width x height. Each frame goes through what training and `eval` apply: the whole
image resized to the network input with K updated (train.data.transforms.resize_to_input), PPN's
detections (threshold and NMS of the run), and, with --marn, K MARN iterations on the frame as
read (train.marn.refiner; crops from the full-resolution frame).

Written to DIR:

    poses/NAME.json    per frame: [{"class", "obj_id", "score", "R" (3x3), "t_mm" (3)}], most confident first
    results.csv        every detection as BOP challenge results (scene_id 0, im_id = the frame's index,
                       t in mm, time = seconds for that frame), as bop_toolkit_lib reads them
    overlays/NAME.png  the frame with each detection's projected model box (cyan) and its class
    summary.json       frames, detections, frames per second (PPN alone; with refinement, both)
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from synthgen.core.files import write_image_atomic, write_text_atomic
from synthgen.core.fonts import load_font
from synthgen.core.geometry import BOX_EDGES, project_segments, transform_points
from synthgen.dataset.bop_io import MM_PER_M
from train.data.decoded import ArraySample
from train.data.transforms import resize_to_input
from train.evaluation.evaluate import write_bop_results
from train.run.run_folder import RunError, load_run

__all__ = ["IMAGE_SUFFIXES", "iter_frames", "predict", "read_camera"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
BOX_COLOUR = (0, 230, 230)


def read_camera(path: str | Path) -> tuple[np.ndarray, tuple[int, int]]:
    """(K (3, 3) float64, (width, height)) from a BOP camera.json.

    Raises:
        RunError: a missing file or field, naming it and the form expected.
    """
    path = Path(path)
    form = 'BOP camera.json: {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ...}'
    try:
        cam = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"--camera {path}: cannot read it ({exc}); expected {form}") from exc
    try:
        if "cam_K" in cam:
            K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
        else:
            K = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]], np.float64)
        size = (int(cam["width"]), int(cam["height"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise RunError(f"--camera {path}: field {exc} missing or malformed; expected {form}") from exc
    if not (K[0, 0] > 0 and K[1, 1] > 0 and size[0] > 0 and size[1] > 0):
        raise RunError(f"--camera {path}: fx, fy, width and height must be positive, got K {K.tolist()}, size {size}")
    return K, size


def iter_frames(source: str | Path) -> Iterator[tuple[str, np.ndarray]]:
    """(name, (H, W, 3) uint8 RGB) of each frame of an image, a folder of images or a video.

    Raises:
        RunError: no such file, an unreadable image, an empty folder, or a video OpenCV cannot open.
    """
    source = Path(source)
    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise RunError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        for f in files:
            yield f.stem, _read_image(f)
    elif source.suffix.lower() in IMAGE_SUFFIXES:
        yield source.stem, _read_image(source)
    elif source.is_file():
        video = cv2.VideoCapture(str(source))
        if not video.isOpened():
            raise RunError(f"{source}: not an image ({', '.join(IMAGE_SUFFIXES)}) and OpenCV cannot open it as a video")
        index = 0
        try:
            while True:
                ok, frame = video.read()
                if not ok:
                    break
                yield f"{source.stem}_{index:06d}", cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                index += 1
        finally:
            video.release()
        if index == 0:
            raise RunError(f"{source}: the video has no frame OpenCV can decode")
    else:
        raise RunError(f"{source}: no such file or folder")


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise RunError(f"{path}: not an image OpenCV can read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _overlay(image: np.ndarray, detections: list[dict[str, Any]], K: np.ndarray, objects: Any) -> Any:
    from PIL import Image, ImageDraw

    tile = Image.fromarray(image)
    draw = ImageDraw.Draw(tile)
    font = load_font(max(10, image.shape[1] // 50))
    size = tile.size
    for det in detections:
        obj = objects.classes[objects.index_of(det["obj_id"])]
        cam = transform_points(obj.box_corners, np.asarray(det["R"]), np.asarray(det["t_mm"]) / MM_PER_M)
        segments = [s for s in project_segments(cam, BOX_EDGES, K, 1.0, size) if s]
        for a, b in segments:
            draw.line([a, b], fill=BOX_COLOUR, width=2)
        if segments:
            draw.text(segments[0][0], f"{det['class']} {det['score']:.2f}", fill=(255, 255, 0), font=font)
    return tile


def predict(
    run_dir: str | Path,
    source: str | Path,
    camera: str | Path,
    out: str | Path,
    marn_run: str | Path | None = None,
    refine: int = 0,
    device: str = "cpu",
    models: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Detect (and refine) objects in each frame of `source`; write DIR's files (module docstring).

    Returns:
        summary.json's dict: {"frames", "detections", "fps_ppn", "fps" (with the refinement), ...}.

    Raises:
        RunError: a bad camera file or input, a frame of another size than the camera's, --refine
            without --marn, runs of other classes, or what load_run raises.
    """
    if refine < 0 or (refine > 0) != (marn_run is not None):
        raise RunError("give --marn MARN_RUN and --refine K >= 1 together (or neither)")
    ppn_run = load_run(run_dir, device, models=models)
    ppn, objects = ppn_run.method, ppn_run.objects
    if not ppn.detects:
        raise RunError(f"--run {run_dir}: a {ppn.name} run detects nothing; give a PPN run (and this one as --marn)")
    marn = render_many = None
    if marn_run is not None:
        marn = load_run(marn_run, device, models=models).method
        if marn.name != "marn" or marn.objects.obj_ids != objects.obj_ids:
            raise RunError(f"--marn {marn_run}: not a MARN run of the PPN run's classes {objects.obj_ids}")
        from train.marn.refine_samples import process_renderer

        render_many = process_renderer(None, marn.options.spp).render_many
    K, (width, height) = read_camera(camera)
    out = Path(out)
    (out / "poses").mkdir(parents=True, exist_ok=True)
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    times = {"ppn_s": 0.0, "refine_s": 0.0}
    frames = detections = 0
    for index, (name, image) in enumerate(iter_frames(source)):
        if image.shape[:2] != (height, width):
            raise RunError(
                f"{source}: frame {name} is {image.shape[1]}x{image.shape[0]}, the camera {camera} says "
                f"{width}x{height}; give the camera file of these images"
            )
        frame_start = times["ppn_s"] + times["refine_s"]
        resized = resize_to_input(ArraySample(str(name), image, K), ppn.input_size)
        x = torch.from_numpy(resized.image).permute(2, 0, 1)[None].float().div_(255.0)
        start = time.perf_counter()
        (found,) = ppn.predict(x, torch.from_numpy(np.asarray(resized.K, np.float32))[None]).detections
        times["ppn_s"] += time.perf_counter() - start
        if marn is not None and found:
            start = time.perf_counter()
            full = torch.from_numpy(image).permute(2, 0, 1)[None].float().div_(255.0)
            (found,) = marn.refine_detections(full, torch.from_numpy(K).float()[None], [found], refine, render_many)[-1]
            times["refine_s"] += time.perf_counter() - start
        frame_s = times["ppn_s"] + times["refine_s"] - frame_start  # this frame's seconds (BOP's "time")
        dets = []
        for d in found:
            obj_id = objects.obj_ids[d.class_index]
            R_np = d.R.double().numpy()
            t_mm = (d.t.double().numpy() * MM_PER_M).tolist()
            dets.append({"class": objects.names[d.class_index], "obj_id": obj_id, "score": float(d.confidence),
                         "R": R_np.tolist(), "t_mm": t_mm})  # fmt: skip
            rows.append({"scene_id": 0, "im_id": index, "obj_id": obj_id, "score": float(d.confidence),
                         "R": R_np, "t": np.asarray(t_mm).reshape(3, 1), "time": frame_s})  # fmt: skip
        write_text_atomic(out / "poses" / f"{name}.json", json.dumps(dets, indent=1))
        write_image_atomic(out / "overlays" / f"{name}.png", _overlay(image, dets, K, objects))
        frames += 1
        detections += len(dets)
    write_bop_results(rows, out / "results.csv")
    total = times["ppn_s"] + times["refine_s"]
    summary = {
        "frames": frames,
        "detections": detections,
        "fps_ppn": frames / times["ppn_s"] if times["ppn_s"] > 0 else math.nan,
        "fps": frames / total if total > 0 else math.nan,
        "refine_iterations": refine,
        "device": str(device),
        "run": str(run_dir),
        "marn": None if marn_run is None else str(marn_run),
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=1))
    speed = f"{summary['fps_ppn']:.2f} fps PPN" + (
        f", {summary['fps']:.2f} fps with {refine} MARN iterations" if marn else ""
    )
    log(f"{frames} frames, {detections} detections -> {out} ({speed}, {device})")
    return summary
