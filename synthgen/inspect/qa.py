"""`synthgen check`: verify a rendered dataset against its manifest, its config and its meshes.

The public name is `synthgen.qa.check_dataset` (`from synthgen.qa import check_dataset`);
this module runs the checks, which live in synthgen.inspect.checks, one module per job
(its package docstring lists them). Every check has a stable short name (`CHECKS`); a failure
names the shard (its path relative to the dataset folder), the sample key and the
instance (0-based index into the sample's gt.json list) where it applies. The manifest
files are read through synthgen.dataset.manifest.

    manifest      DIR/dataset.json exists, parses, has the format fields, was written by
                  this format version, its config rebuilds into a SceneConfig whose hash is
                  the recorded config_hash, its shards are the ones the config plans, its
                  state is "complete", and no shard-*.tar on disk is missing from it.
    checksum      every listed shard exists, with the manifest's byte size and sha256.
    key_to_shard  every key of DIR[/split]/key_to_shard.json is in the shard of that index
                  (the NNNNNN of shard-NNNNNN.tar) and in no other; every key of a shard is
                  in key_to_shard.json; no key is in two shards (of any split); each shard
                  holds the keys and sample count its manifest record lists.
    decode        every sample decodes (image, depth, camera, gt, gt_info, both masks;
                  synthgen.dataset.shards.decode_sample), the image (and depth) are
                  camera.width x camera.height of the recorded config, depth is present
                  when output.depth, there is one mask, visible mask and gt_info per gt
                  instance, every obj_id is a class of the config, every R is a rotation.
    spec          the sample's recorded SceneSpec (KEY.synthgen.json) agrees with its BOP
                  annotations: cam_K = spec K with (cx, cy) shifted by the augmentation,
                  each gt pose = (Rz R, Rz t) of the spec's object, same classes
                  (sampler.augmented_camera_and_poses, to 1e-9).
    bounds        each translation lies in the Eq. 3.12 bounds of the recorded config (see
                  `checks.own_classes.check_translation_bounds` for exactly what is tested).
    in_view       in_view_fract >= pose.min_in_view, recomputed from the registry mesh
                  (welded, as the sampler uses it), the stored final pose and the stored
                  final K (synthgen.core.silhouette), not read back from the annotations.
    mask          the stored full mask (mask.json) matches the projected mesh
                  (Silhouette.image_mask()) with IoU >= MASK_MIN_IOU, and the visible mask
                  (mask_visib.json) lies inside the full mask.
    gt_info       the stored gt_info equals BOP's definitions recomputed here:
                  px_count_visib = mask_visib.sum(), bbox_visib from mask_visib,
                  px_count_all and bbox_obj from the recomputed full silhouette on its
                  unbounded canvas, visib_fract = px_count_visib / px_count_all (to 1e-9),
                  px_count_valid = (mask & depth > 0).sum() when depth is stored; an
                  instance with px_count_visib 0 has bbox_obj = bbox_visib = [-1, -1, -1, -1]
                  (calc_gt_info computes a box only when px_count_visib > 0).

Without a scene config (a bop-webdataset from elsewhere: dataset.json with config null,
as `synthgen import-bop` writes it, or no dataset.json at all, the shards then found by
globbing shard-*.tar) the checks that need only the dataset's own models
(DIR/models/obj_XXXXXX.ply, BOP, mm), poses and cameras run, and `spec` and `bounds` are
reported as not applicable (CheckReport.not_applicable; likewise manifest and checksum
without dataset.json, in_view without `min_in_view`, mask and gt_info when no sample has
those members), never as failures:

    decode        the sample decodes, the image is the size its camera.json states (when it
                  states "width" and "height"; else BOP's DIR/camera.json, if any; each
                  image may have its own size), cam_K, R and t are finite, R is a rotation
                  to shards.ROTATION_ATOL (1e-2 in |R R^T - I| and |det R - 1|: BOP's
                  6-decimal rotations are within 2.6e-6 of one, LM-O's within 3.1e-4 from
                  their sources; import-bop stores the nearest rotation anyway), every
                  obj_id has a readable model.
                  A camera.json with BOP's cam_R_w2c / cam_t_w2c has both, R a rotation
                  likewise. A DIR/models_eval (BOP's evaluation meshes) lists the objects of
                  DIR/models, each with its PLY; masks are checked against DIR/models.
    in_view       in_view_fract >= `min_in_view` (`synthgen check --min-in-view`), only
                  when given; from the model, pose and K as above.
    mask          mask_visib lies inside mask (exactly: BOP's calc_gt_masks makes both from
                  one render); mask matches our silhouette of the model to the tolerance below.
    gt_info       what BOP's calc_gt_info defines, on the other tool's own render and depth
                  test (visible = rendered distance within 15 mm of the sensor's, or no
                  sensor depth), so not what an id map would give: visib_fract =
                  px_count_visib / px_count_all to 1e-6 (BOP computes it from the two);
                  px_count_visib against mask_visib.sum() and px_count_valid against the
                  mask pixels with depth > 0 (when depth is stored), each to the count
                  tolerance below of that mask (calc_gt_info and calc_gt_masks render
                  separately, possibly with different renderers); px_count_all and bbox_obj
                  against our silhouette, bbox_visib against mask_visib, to the tolerances
                  below; when px_count_visib is 0, bbox_obj and bbox_visib must be
                  [-1, -1, -1, -1], BOP's value, and no box is recomputed.

The tolerance. Another renderer's masks differ from our pixel-centre silhouette at edge
pixels: sub-pixel rasterisation and anti-aliased masks thresholded at some coverage flip
pixels whose centres lie within ~0.71 px (half a pixel diagonal) of the true edge, and no
others (a pixel farther from every edge is wholly inside or outside). tests/test_qa.py
measures it on a box whose masks come from an independent rasteriser (convex hull of the
projected corners, 4x4 samples per pixel, mask = coverage >= 0.5) over 40 random poses,
30-200 px across: IoU 0.971-0.999, px_count_all differing by up to 2.9 % of the count but
at most 1/6 of the silhouette's perimeter pixels (P, the silhouette pixels with an
8-neighbour outside it), bbox x, y within 1 px and w, h within 2 px (bop_toolkit's
calc_2d_bbox writes w = x_max - x_min, ours x_max - x_min + 1, and the extreme pixel may
flip). So:

    mask          every differing pixel lies in the 1-px band on either side of our
                  silhouette's edge (an 8-neighbour of the other value), and IoU >=
                  FOREIGN_MASK_MIN_IOU (0.9) unless the differing pixels are no more than P'
                  (our in-image mask's edge pixels: one layer of them; a thin or small mask's
                  IoU falls below 0.9 from edge pixels alone); a mask moved by 2 px or more
                  fails the band test. BOP's OpenGL renderer samples pixel i at u = i + 0.5
                  (renderer_vispy's projection puts u at window x = u, GL samples x + 0.5): a
                  half-pixel shift, inside the band (tests/test_bop_real_layouts.py measures
                  it on 150 poses: differing pixels <= 0.6 P', IoU >= 0.92, boxes within 1 px).
    counts        px_count_all within max(FOREIGN_COUNT_REL_TOL (2 %) of ours,
                  FOREIGN_COUNT_EDGE_FRACTION (0.5) x P): half the perimeter is what a
                  renderer biased by half a pixel along the whole edge would add or lose,
                  three times the worst case measured; 2 % covers large objects. The same
                  rule, with P of mask_visib or of mask, for px_count_visib and px_count_valid.
    bbox_obj      each of x, y, w, h within FOREIGN_BBOX_TOL_PX (2) of our silhouette's box
                  in BOP's convention (calc_2d_bbox: w = x_max - x_min; synthgen writes
                  x_max - x_min + 1, 1 px off, also accepted).
    bbox_visib    likewise against the box of mask_visib: x, y within 1 px, w, h within 2.

The per-sample checks (decode .. gt_info) cost one silhouette per instance (a few ms);
`max_samples` bounds them. The dataset-wide checks (manifest, checksum, key_to_shard)
always cover every shard.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from synthgen.dataset.manifest import key_to_shard_path, manifest_path
from synthgen.inspect.checks.foreign_models import ForeignModels, check_models_eval
from synthgen.inspect.checks.foreign_sample import ForeignSampleChecks
from synthgen.inspect.checks.key_layout import KeyLocations, check_key_to_shard, check_unique_keys
from synthgen.inspect.checks.manifest import check_recorded_config, check_stray_shards, open_manifest
from synthgen.inspect.checks.own_classes import ConfigClasses
from synthgen.inspect.checks.own_sample import OwnSampleChecks
from synthgen.inspect.checks.report import CheckReport
from synthgen.inspect.checks.shards import check_shard

__all__ = ["check_dataset"]

_NO_CONFIG = "no scene config in dataset.json: only models, poses and cameras were checked"
_MALFORMED = (KeyError, TypeError, ValueError, AttributeError)  # an annotation of an unexpected shape


def check_dataset(path: str | Path, max_samples: int | None = None, min_in_view: float | None = None) -> CheckReport:
    """Check a dataset folder (see the module docstring for each check).

    Public as `synthgen.qa.check_dataset`. A folder written by `synthgen render` is checked
    against its recorded config; one without a config (`import-bop`, or shards of another
    tool, with or without dataset.json) gets the checks that need only models, poses and
    cameras ("Without a scene config" in the module docstring), the others reported as
    not applicable.

    Args:
        path: the dataset folder (holding dataset.json, or shard-*.tar and models/).
        max_samples: run the per-sample checks (decode, spec, bounds, in_view, mask,
            gt_info) on at most this many samples, in shard order; None checks all.
            manifest, checksum and key_to_shard always cover every shard.
        min_in_view: in_view_fract bound for every instance; None: the config's
            pose.min_in_view, and no in_view check for a dataset without a config.

    Returns:
        A CheckReport; `report.ok` is True when nothing failed.

    Raises:
        ValueError: max_samples < 0, or min_in_view outside [0, 1].
    """
    if max_samples is not None and max_samples < 0:
        raise ValueError(f"max_samples must be >= 0 or None, got {max_samples}")
    if min_in_view is not None and not 0.0 <= min_in_view <= 1.0:
        raise ValueError(f"min_in_view must be in [0, 1], got {min_in_view}")
    root = Path(path)
    report = CheckReport(str(root), max_samples=max_samples)
    has_manifest = manifest_path(root).exists()
    manifest = open_manifest(root, report, has_manifest)
    if manifest is None:
        return report
    samples = _sample_checks(root, manifest, report, min_in_view)

    def check_sample(rel: str, key: str, members: dict[str, bytes]) -> None:
        if samples is None or (max_samples is not None and report.checked_samples >= max_samples):
            return
        report.checked_samples += 1
        try:
            samples.check(rel, key, members)
        except _MALFORMED as exc:
            report.add("decode", f"malformed annotation ({exc!r})", rel, key)

    locations = KeyLocations()
    for rel, record in sorted(manifest["shards"].items()):
        check_shard(root, rel, record, has_manifest, locations, report, check_sample)
    check_unique_keys(locations, report)
    for split in sorted(locations.splits):
        if has_manifest or key_to_shard_path(root, split).exists():
            check_key_to_shard(root, split, locations, report)
    if samples is not None:
        samples.finish()
    if has_manifest:
        check_stray_shards(root, manifest, report)
    return report


def _sample_checks(
    root: Path, manifest: dict[str, Any], report: CheckReport, min_in_view: float | None
) -> OwnSampleChecks | ForeignSampleChecks | None:
    """The per-sample checks that fit the dataset: against its recorded config, or (no config)
    against its own models, with the checks that need a config marked not applicable; None
    when the recorded config does not rebuild (reported)."""
    if manifest.get("config") is None:
        models = ForeignModels(root, report)
        check_models_eval(root, report)
        for check in ("spec", "bounds"):
            report.skip(check, _NO_CONFIG)
        if min_in_view is None:
            report.skip("in_view", "no scene config and no --min-in-view bound")
        return ForeignSampleChecks(models, report, min_in_view)
    config = check_recorded_config(manifest, report)
    if config is None:
        return None
    return OwnSampleChecks(config, ConfigClasses(config, report), report, min_in_view)
