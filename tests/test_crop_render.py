"""Crop renders of the die: silhouette where the mesh projects, motion with the pose, the worker pool.

Real Mitsuba renders, tiny (48 px, 2 spp), marked slow. On a failed silhouette comparison the
test writes the render and the projected vertices under tmp_path.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from synthgen.assets.mesh import read_ply
from synthgen.dataset.bop_io import MM_PER_M, box_corners_model, write_models_folder
from train.marn.crop_render import CropRenderer, CropRenderPool, CropRequest
from train.marn.crop_window import crop_windows

pytestmark = pytest.mark.slow

SIZE = 48
SPP = 2
K_IMAGE = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
K_RESIZED = np.array([[600.0, 0.0, 319.5], [0.0, 450.0, 179.5], [0.0, 0.0, 1.0]])  # fx != fy: a resized image
BBOX_TOL_PX = 2.0


@pytest.fixture(scope="module")
def die_models(registry, tmp_path_factory) -> tuple[str, int]:
    """(BOP models folder, obj_id) of the die, as `synthgen render` writes DIR/models."""
    models = write_models_folder(tmp_path_factory.mktemp("die_dataset"), registry, ["die"])
    return str(models), registry.get("die").class_id


@pytest.fixture(scope="module")
def renderer():
    r = CropRenderer(spp=SPP)
    yield r
    r.close()


def _request(models: tuple[str, int], R: np.ndarray, t: np.ndarray, K: np.ndarray = K_IMAGE, seed: int = 0):
    """A zoom-window crop request of the die at (R, t) in an image with intrinsics K."""
    import json

    folder, obj_id = models
    info = json.loads((Path(folder) / "models_info.json").read_text())[str(obj_id)]
    corners = torch.tensor(box_corners_model(info))
    win = crop_windows(torch.tensor(R)[None], torch.tensor(t)[None], torch.tensor(K), corners, SIZE)
    return CropRequest(folder, obj_id, R, t, win.K_crop[0].numpy(), SIZE, seed)


def _projected_vertex_box(models: tuple[str, int], req: CropRequest) -> np.ndarray:
    """(x0, y0, x1, y1) of the mesh vertices projected with K_crop, crop pixel centres."""
    folder, obj_id = models
    v = read_ply(Path(folder) / f"obj_{obj_id:06d}.ply").vertices / MM_PER_M
    cam = v @ np.asarray(req.R).T + req.t
    uv = cam[:, :2] / cam[:, 2:] * np.diag(req.K_crop)[:2] + req.K_crop[:2, 2]
    return np.concatenate([uv.min(0), uv.max(0)])


def _mask_box(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], float)


def _save(tmp_path: Path, name: str, rgb: np.ndarray) -> Path:
    from PIL import Image

    out = tmp_path / f"{name}.png"
    Image.fromarray((rgb * 255).astype(np.uint8)).save(out)
    return out


POSES = [
    (Rotation.from_euler("xyz", (30, 40, 10), degrees=True).as_matrix(), np.array([0.02, -0.01, 0.3])),
    (Rotation.from_euler("xyz", (-70, 5, 120), degrees=True).as_matrix(), np.array([-0.05, 0.03, 0.5])),
]


@pytest.mark.parametrize("K", [K_IMAGE, K_RESIZED], ids=["square", "fx!=fy"])
@pytest.mark.parametrize("pose", range(len(POSES)))
def test_the_silhouette_is_where_the_mesh_vertices_project(renderer, die_models, tmp_path, K, pose):
    R, t = POSES[pose]
    req = _request(die_models, R, t, K)
    crop = renderer.render(req)
    assert crop.rgb.shape == (SIZE, SIZE, 3) and crop.rgb.dtype == np.float32
    assert 0.0 <= crop.rgb.min() and crop.rgb.max() <= 1.0
    assert crop.mask.sum() > 100 and np.all(crop.rgb[crop.alpha == 0] == 0)  # black background
    assert crop.rgb[crop.mask].mean() > 0.2  # lit, not black
    expected, got = _projected_vertex_box(die_models, req), _mask_box(crop.mask)
    if np.abs(expected - got).max() > BBOX_TOL_PX:
        path = _save(tmp_path, "crop", crop.rgb)
        pytest.fail(f"mask box {got} vs projected vertices {expected.round(2)} (see {path})")


def test_a_pose_moved_along_plus_x_renders_further_right(renderer, die_models):
    R, t = POSES[0]
    req = _request(die_models, R, t)
    dx = 0.004  # metres: about 7 crop pixels at this zoom
    moved = CropRequest(req.models_dir, req.obj_id, R, t + [dx, 0.0, 0.0], req.K_crop, SIZE)
    a, b = renderer.render(req).alpha, renderer.render(moved).alpha
    cols = np.arange(SIZE)
    shift = (b.sum(0) @ cols) / b.sum() - (a.sum(0) @ cols) / a.sum()
    expected = req.K_crop[0, 0] * dx / t[2]
    assert shift == pytest.approx(expected, abs=1.0)
    rows = np.arange(SIZE)
    assert (b.sum(1) @ rows) / b.sum() == pytest.approx((a.sum(1) @ rows) / a.sum(), abs=0.3)


def test_the_cached_scene_renders_what_a_rebuilt_scene_renders(renderer, die_models):
    rebuilt = CropRenderer(spp=SPP, cache_scenes=False)
    try:
        for R, t in POSES:
            req = _request(die_models, R, t)
            a, b = renderer.render(req), rebuilt.render(req)
            np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-4)
            assert np.abs(a.rgb - b.rgb).mean() < 0.01
    finally:
        rebuilt.close()


def test_a_request_behind_the_camera_is_refused(renderer, die_models):
    req = _request(die_models, *POSES[0])
    bad = CropRequest(req.models_dir, req.obj_id, req.R, np.array([0.0, 0.0, -0.3]), req.K_crop, SIZE)
    with pytest.raises(ValueError, match=r"CropRequest\.t"):
        renderer.render(bad)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    status = Path(f"/proc/{pid}/status")
    return not (status.exists() and "zombie" in status.read_text())


def test_the_worker_pool_renders_what_the_process_renders_and_leaves_no_process(renderer, die_models):
    requests = [_request(die_models, R, t, seed=k) for k, (R, t) in enumerate(POSES * 2)]
    pool = CropRenderPool(workers=2, variant=renderer.variant, spp=SPP)
    try:
        pids = pool.pids
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        future = pool.submit(requests)
        crops = future.result(timeout=240)
    finally:
        pool.close()
    assert not any(_alive(p) for p in pids)
    mine = renderer.render_many(requests)
    assert len(crops) == len(mine)
    for theirs, ours in zip(crops, mine, strict=True):
        np.testing.assert_allclose(theirs.rgb, ours.rgb, atol=1e-5)
        np.testing.assert_allclose(theirs.alpha, ours.alpha, atol=1e-5)
    with pytest.raises(RuntimeError, match="after close"):
        pool.submit(requests)
