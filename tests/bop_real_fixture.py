"""BOP scenewise folders written the way BOP's own tools write them, for import-bop / check tests.

What is mimicked, and from where (bop_toolkit):
- JSON: inout.save_json's layout (one image per line, keys in numeric order, json.dumps with
  sort_keys); rotations rounded to 6 decimals on top of a source error of ~1e-4 (LM-O's
  cam_R_m2c are orthonormal only to ~2e-4), translations in mm to 8 decimals, K as LM-O's.
- Masks and gt_info: scripts/calc_gt_masks.py and calc_gt_info.py. The model is rendered alone
  (depth > 0 is its silhouette), at the image size for mask/ and on a 3x canvas for px_count_all
  and bbox_obj; the visible mask is visibility.estimate_visib_mask_gt in "bop19" mode (distance
  images, delta 15 mm, missing depth counts as visible); px_count_valid counts silhouette pixels
  with a depth measurement; bbox_* come from misc.calc_2d_bbox (w = x_max - x_min) and are
  [-1, -1, -1, -1] when px_count_visib is 0.
- The renderer: OpenGL samples pixel i at window x = i + 0.5, and renderer_vispy's projection
  puts the point K projects to u at window x = u, so BOP's pixel i is covered when u = i + 0.5
  is inside: our rasteriser with cx, cy lowered by 0.5 (a half-pixel shift against the
  silhouettes `synthgen check` computes).
- Images: 8-bit rgb/ PNG (or ITODD's gray/ TIFF), 16-bit depth PNG (pypng's greyscale 16-bit,
  written here by OpenCV; or ITODD's depth TIFF), depth_mm = value * depth_scale, sensor noise
  and holes; masks 0/255 PNG.
- Models: binary little-endian PLY with x y z nx ny nz red green blue (mm), models_info.json
  (diameter, min_*, size_*, symmetries_discrete to 6 decimals); models_eval/ the same objects
  resampled (subdivided).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image

from synthgen.core.raster import nearest_depth

LMO_K = (572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0)
DELTA_MM = 15.0  # calc_gt_info / calc_gt_masks visibility tolerance
NO_BOX = [-1, -1, -1, -1]


def save_json(path: Path, content: dict) -> None:
    """bop_toolkit inout.save_json: '{', one '  "key": json' line per entry in key order, '}'."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f'  "{k}": {json.dumps(content[k], sort_keys=True)}' for k in sorted(content)]
    path.write_text("{\n" + ",\n".join(lines) + "\n}")


def meshes_mm() -> dict[int, trimesh.Trimesh]:
    """Three LM-O-sized objects (mm) with LM-O's ids: 1 a box ("ape"), 5 a can, 10 an egg box."""
    return {
        1: trimesh.creation.box(extents=(60.0, 45.0, 50.0)),
        5: trimesh.creation.cylinder(radius=40.0, height=100.0, sections=32),
        10: trimesh.creation.icosphere(subdivisions=2, radius=1.0).apply_scale((55.0, 40.0, 30.0)),
    }


def write_ply(path: Path, mesh: trimesh.Trimesh) -> None:
    """BOP's model PLY: binary little endian, x y z nx ny nz (float) red green blue (uchar)."""
    v = np.asarray(mesh.vertices, dtype="<f4")
    n = np.asarray(mesh.vertex_normals, dtype="<f4")
    faces = np.asarray(mesh.faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment VCGLIB generated\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    vert = np.zeros(len(v), dtype=[("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    vert["p"], vert["n"], vert["c"] = v, n, (180, 120, 60)
    face = np.zeros(len(faces), dtype=[("k", "u1"), ("i", "<i4", 3)])
    face["k"], face["i"] = 3, faces
    path.write_bytes(header.encode("ascii") + vert.tobytes() + face.tobytes())


def _round_transform(R: np.ndarray, rng: np.random.Generator, source_error: float) -> list[float]:
    return [round(float(x), 6) for x in (R + rng.normal(0.0, source_error, (3, 3))).reshape(-1)]


def write_models(folder: Path, meshes: dict[int, trimesh.Trimesh], rng: np.random.Generator) -> None:
    """obj_XXXXXX.ply + models_info.json (calc_model_info's fields; object 10 has a 180 degree symmetry)."""
    folder.mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, mesh in meshes.items():
        write_ply(folder / f"obj_{obj_id:06d}.ply", mesh)
        v = np.asarray(mesh.vertices)
        lo, size = v.min(axis=0), v.max(axis=0) - v.min(axis=0)
        d = np.sqrt(((v[:, None, :] - v[None, :, :]) ** 2).sum(-1)).max()
        entry = {"diameter": float(d)}
        entry.update({f"min_{a}": float(x) for a, x in zip("xyz", lo, strict=True)})
        entry.update({f"size_{a}": float(x) for a, x in zip("xyz", size, strict=True)})
        if obj_id == 10:  # LM-O's egg box and glue carry a 6-decimal, slightly non-orthonormal symmetry
            S = np.eye(4)
            S[:3, :3] = np.diag([-1.0, -1.0, 1.0])
            S[:3, :3] = np.asarray(_round_transform(S[:3, :3], rng, 1e-4)).reshape(3, 3)
            S[:3, 3] = (0.232611, 0.694388, -0.081792)
            entry["symmetries_discrete"] = [[round(float(x), 6) for x in S.reshape(-1)]]
        info[obj_id] = entry
    save_json(folder / "models_info.json", info)


def bop_render_depth(
    mesh: trimesh.Trimesh, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray, size: tuple[int, int], canvas: int = 1
) -> np.ndarray:
    """Depth (mm, 0 = no object) of the model alone, as BOP's OpenGL renderer samples it.

    canvas 3: calc_gt_info's 3W x 3H canvas with the principal point moved by (W, H).
    """
    width, height = size
    cam = np.asarray(mesh.vertices) @ R.T + t_mm
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2] - 0.5 + (canvas - 1) // 2 * width
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2] - 0.5 + (canvas - 1) // 2 * height
    faces = np.asarray(mesh.faces)
    tri_uv = np.stack([u, v], axis=1)[faces]
    _, z = nearest_depth(tri_uv, cam[:, 2][faces], (canvas * height, canvas * width))
    return np.where(np.isfinite(z), z, 0.0)


def dist_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """misc.depth_im_to_dist_im_fast: distance from the camera centre of each pixel's 3D point."""
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    X = (xs - K[0, 2]) * depth / K[0, 0]
    Y = (ys - K[1, 2]) * depth / K[1, 1]
    return np.sqrt(X**2 + Y**2 + depth**2)


def calc_2d_bbox(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    ys, xs = np.nonzero(mask)
    xs, ys = xs - offset[0], ys - offset[1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


@dataclass
class Placement:
    """One instance: obj_id and the true pose (R, t in mm); its stored R is rounded with an error."""

    obj_id: int
    t_mm: tuple[float, float, float]
    R: np.ndarray | None = None


@dataclass
class SceneSpec:
    """One BOP scene folder: images {im_id: [Placement, ...]} and how the files are written."""

    images: dict[int, list[Placement]]
    size: tuple[int, int] = (640, 480)
    K: tuple[float, ...] = LMO_K
    depth_scale: float = 1.0
    image: str = "rgb"  # "rgb" (PNG) or "gray" (ITODD: 8-bit TIFF)
    depth_ext: str = ".png"  # ".png" (16-bit) or ".tif" (ITODD), None: no depth/
    w2c: bool = False  # scene_camera.json carries cam_R_w2c / cam_t_w2c (T-LESS, YCB-V, ...)
    gt_info: bool = True
    masks: bool = True
    holes: dict[int, tuple[slice, slice]] = field(default_factory=dict)  # im_id -> missing-depth region
    source_error: float = 6e-5  # per-entry error of the stored rotations before their 6-decimal rounding


def write_scene(scene_dir: Path, spec: SceneSpec, meshes: dict[int, trimesh.Trimesh], rng) -> dict[int, list[dict]]:
    """Write one scene folder as BOP's tools would; return {im_id: gt_info list} (also when not written)."""
    width, height = spec.size
    K = np.asarray(spec.K, dtype=np.float64).reshape(3, 3)
    scene_gt, scene_camera, scene_gt_info = {}, {}, {}
    for im_id, placements in spec.images.items():
        gts, renders = [], []
        for p in placements:
            R_true = p.R if p.R is not None else _random_rotation(rng)
            cam_R = _round_transform(R_true, rng, spec.source_error)
            cam_t = [round(float(x), 8) for x in p.t_mm]
            gts.append({"cam_R_m2c": cam_R, "cam_t_m2c": cam_t, "obj_id": p.obj_id})
            R_stored, t = np.asarray(cam_R).reshape(3, 3), np.asarray(cam_t)  # BOP renders the stored pose
            renders.append(
                (
                    bop_render_depth(meshes[p.obj_id], R_stored, t, K, spec.size),
                    bop_render_depth(meshes[p.obj_id], R_stored, t, K, spec.size, canvas=3),
                )
            )
        # the sensor: the nearest surface (or a table at 1.3 m), noise of a few mm, rounded to its units
        scene = np.full((height, width), 1300.0)
        for depth, _ in renders:
            scene = np.where((depth > 0) & (depth < scene), depth, scene)
        scene = scene + rng.normal(0.0, 1.5, scene.shape)
        if im_id in spec.holes:
            scene[spec.holes[im_id]] = 0.0
        values = np.rint(scene / spec.depth_scale).astype(np.uint16)
        depth_mm = values.astype(np.float64) * spec.depth_scale
        dist_im = dist_image(depth_mm, K)
        infos = []
        for g, (depth, large) in enumerate(renders):
            dist_gt = dist_image(depth, K)
            mask = dist_gt > 0
            visib = ((dist_gt - dist_im <= DELTA_MM) | (dist_im == 0)) & (dist_gt > 0)
            px_all, px_visib = int((large > 0).sum()), int(visib.sum())
            infos.append(
                {
                    "bbox_obj": calc_2d_bbox(large > 0, (width, height)) if px_visib else NO_BOX,
                    "bbox_visib": calc_2d_bbox(visib) if px_visib else NO_BOX,
                    "px_count_all": px_all,
                    "px_count_valid": int((dist_im[mask] > 0).sum()),
                    "px_count_visib": px_visib,
                    "visib_fract": px_visib / px_all if px_all else 0.0,
                }
            )
            if spec.masks:
                for kind, m in (("mask", mask), ("mask_visib", visib)):
                    (scene_dir / kind).mkdir(parents=True, exist_ok=True)
                    Image.fromarray((255 * m).astype(np.uint8)).save(scene_dir / kind / f"{im_id:06d}_{g:06d}.png")
        colour = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        for depth, _ in renders:
            colour[depth > 0] = rng.integers(0, 256, 3, dtype=np.uint8)
        if spec.image == "gray":
            (scene_dir / "gray").mkdir(parents=True, exist_ok=True)
            Image.fromarray(colour[..., 0]).save(scene_dir / "gray" / f"{im_id:06d}.tif")
        else:
            (scene_dir / "rgb").mkdir(parents=True, exist_ok=True)
            Image.fromarray(colour).save(scene_dir / "rgb" / f"{im_id:06d}.png")
        if spec.depth_ext is not None:
            (scene_dir / "depth").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(scene_dir / "depth" / f"{im_id:06d}{spec.depth_ext}"), values)
        camera = {"cam_K": list(spec.K), "depth_scale": spec.depth_scale}
        if spec.w2c:
            camera["cam_R_w2c"] = _round_transform(_random_rotation(rng), rng, spec.source_error)
            camera["cam_t_w2c"] = [round(float(x), 6) for x in rng.uniform(-500, 500, 3)]
        scene_gt[im_id], scene_camera[im_id], scene_gt_info[im_id] = gts, camera, infos
    save_json(scene_dir / "scene_gt.json", scene_gt)
    save_json(scene_dir / "scene_camera.json", scene_camera)
    if spec.gt_info:
        save_json(scene_dir / "scene_gt_info.json", scene_gt_info)
    return scene_gt_info


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def lmo_scene() -> SceneSpec:
    """Two images of LM-O's scene 2: an occlusion, a fully hidden instance, a truncated one, depth holes."""
    return SceneSpec(
        images={
            3: [
                Placement(1, (-60.0, 20.0, 900.0)),
                Placement(5, (-10.0, 5.0, 1000.0)),
                Placement(10, (120.0, 60.0, 950.0)),
            ],
            97: [
                Placement(5, (0.0, 0.0, 850.0), R=np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])),  # can, facing us
                Placement(1, (0.0, 0.0, 1050.0), R=np.eye(3)),  # behind the can: px_count_visib 0
                Placement(10, (-520.0, 0.0, 900.0)),  # over the left border
            ],
        },
        holes={3: (slice(262, 282), slice(380, 400))},  # on the egg box: missing depth counts as visible
    )


def write_split(root: Path, scenes: dict[int, SceneSpec], seed: int = 0, models_eval: bool = True) -> dict:
    """ROOT/models/ (+ models_eval/) and ROOT/test/NNNNNN/ per scene; returns {scene_id: {im_id: gt_info}}."""
    rng = np.random.default_rng(seed)
    meshes = meshes_mm()
    write_models(root / "models", meshes, np.random.default_rng(seed + 1))
    if models_eval:
        write_models(
            root / "models_eval", {k: m.subdivide() for k, m in meshes.items()}, np.random.default_rng(seed + 1)
        )
    return {sid: write_scene(root / "test" / f"{sid:06d}", spec, meshes, rng) for sid, spec in scenes.items()}
