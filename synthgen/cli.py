"""The synthgen CLI: assets, poses, render, check, preview, stats, import-bop, export-bop, export-coco, render-preview.

The end-to-end demo (assets to a trained PPN) is `python -m train.demo`; synthgen never imports train.

Errors a user can cause (bad scene, bad mesh, unknown class) end with a one-line
message naming the file and field, and exit status 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def _cmd_assets_list(args: argparse.Namespace) -> int:
    from synthgen.assets.registry import load_registry
    from synthgen.assets.table import class_table

    for line in class_table(load_registry(args.asset_dir)):
        print(line)
    return 0


def _cmd_assets_show(args: argparse.Namespace) -> int:
    from synthgen.assets.registry import load_registry
    from synthgen.assets.table import labelled_meshes, resolve_names
    from synthgen.inspect.asset_sheet import turntable_sheet

    registry = load_registry(args.asset_dir)
    names = resolve_names(registry, args.names)
    is_die = all(registry.get(n).builder == "die" for n in names)
    out = turntable_sheet(
        labelled_meshes(registry, names), args.out, views=args.views, top_and_bottom=is_die or args.top_and_bottom
    )
    print(f"wrote {out} ({len(names)} asset(s), {args.views} views each)")
    return 0


def _cmd_assets_import(args: argparse.Namespace) -> int:
    from synthgen.assets.importer import import_mesh

    meta = import_mesh(
        Path(args.mesh), args.name, units=args.units, into=Path(args.into), decimate=args.decimate,
        points=args.points, clean=not args.no_clean,
    )  # fmt: skip
    print(f"imported {args.mesh} as {args.name!r}: {meta}")
    return 0


def _cmd_assets_import_bop(args: argparse.Namespace) -> int:
    from synthgen.dataset.bop_models import import_bop_models

    metas = import_bop_models(Path(args.models_dir), Path(args.into), prefix=args.prefix, points=args.points)
    for meta in metas:
        print(f"imported {meta}")
    print(f"{len(metas)} BOP classes from {args.models_dir} into {args.into} (class ids = BOP obj_ids)")
    return 0


def _cmd_assets_build(args: argparse.Namespace) -> int:
    from synthgen.assets.build import build_builtin_assets

    for line in build_builtin_assets(update_meta=args.update_meta):
        print(line)
    return 0


def _cmd_poses(args: argparse.Namespace) -> int:
    from synthgen.inspect.pose_preview import write_pose_preview

    out = write_pose_preview(args.scene, args.out, n_images=args.n, seed=args.seed)
    print(f"wrote {out}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from synthgen.dataset.pipeline import run_render
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.overrides import with_overrides

    config = with_overrides(
        load_scene_config(args.scene), images=args.images, shard_size=args.shard_size, renderer=args.renderer,
        seed=args.seed,
    )  # fmt: skip
    from synthgen.scene.backgrounds import BackgroundLibrary
    from synthgen.scene.poses import check_scene_feasible

    if config.render.renderer == "mitsuba" and not args.ray:
        from synthgen.render.mitsuba_variants import start_variant_probes

        start_variant_probes()  # a head start: they run while the checks below do (run_render takes them up)
    check_scene_feasible(config)  # an infeasible pose section or count fails here (exit 2), before any render
    # A background folder with no usable photo fails here too; skipped photos are counted once.
    if line := BackgroundLibrary.from_config(config.background).skip_summary():
        print(line, file=sys.stderr)
    try:
        summary = run_render(config, args.out, workers=args.workers, ray_address=args.ray)
    except RuntimeError as exc:
        print(f"synthgen: error: {exc}", file=sys.stderr)
        return 1
    print(summary.line())
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    import json

    from synthgen.inspect.qa import check_dataset

    if not Path(args.dir).is_dir():  # bad input (exit 2), not a dataset that fails its checks (exit 1)
        raise FileNotFoundError(f"{args.dir}: no such folder (expected a dataset folder written by synthgen render)")
    report = check_dataset(args.dir, max_samples=args.max_samples, min_in_view=args.min_in_view)
    print(json.dumps(report.to_dict(), indent=1) if args.json else report.text())
    return 0 if report.ok else 1


def _cmd_preview(args: argparse.Namespace) -> int:
    from synthgen.inspect.preview import write_preview

    print(f"wrote {write_preview(args.dir, args.out, n=args.n, split=args.split, on_error=args.on_error)}")
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from synthgen.inspect.stats import write_stats

    print(f"wrote {write_stats(args.dir, args.out, on_error=args.on_error)}")
    return 0


def _cmd_import_bop(args: argparse.Namespace) -> int:
    from synthgen.dataset.bop_convert import import_bop

    out = import_bop(args.split_dir, args.models, args.out, shard_size=args.shard_size, split=args.split)
    print(f"imported {args.split_dir} into {out}")
    return 0


def _cmd_export_bop(args: argparse.Namespace) -> int:
    from synthgen.dataset.bop_convert import export_bop

    print(f"exported {args.dir} to {export_bop(args.dir, args.out, on_error=args.on_error)} (bop-scenewise)")
    return 0


def _cmd_export_coco(args: argparse.Namespace) -> int:
    from synthgen.dataset.coco import export_coco

    print(export_coco(args.dir, args.out, split=args.split).line())
    return 0


def _cmd_render_preview(args: argparse.Namespace) -> int:
    from synthgen.inspect.render_preview import write_render_preview

    out = write_render_preview(args.scene, args.out, n_images=args.n, renderer=args.renderer)
    print(f"wrote {out}")
    return 0


def _add_on_error(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--on-error",
        choices=["raise", "skip"],
        default="raise",
        help="a bad sample or corrupt shard: stop with an error naming shard, key and member (raise, the "
        "default; exit 2), or leave it out and print the count (skip)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `synthgen` (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="synthgen", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    assets = sub.add_parser("assets", help="object classes: list, show, import, build")
    asub = assets.add_subparsers(dest="assets_command", required=True)
    p = asub.add_parser("list", help="print the class table")
    p.add_argument("--asset-dir", action="append", default=[], help="extra metadata folder (imported assets)")
    p.set_defaults(func=_cmd_assets_list)
    p = asub.add_parser("show", help="draw a turntable sheet of one or more assets")
    p.add_argument("names", nargs="+", help="class names, or 'all', or 'toys'")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--views", type=int, default=6, help="turntable views per asset (default 6)")
    p.add_argument("--top-and-bottom", action="store_true",
                   help="add views from above and below (always added when every asset is a die)")  # fmt: skip
    p.add_argument("--asset-dir", action="append", default=[], help="extra metadata folder (imported assets)")
    p.set_defaults(func=_cmd_assets_show)
    p = asub.add_parser("import", help="import a mesh (OBJ, PLY, GLB/glTF, USD/USDZ) as a new class")
    p.add_argument("mesh", help="mesh file")
    p.add_argument("--name", required=True, help="class name (lower case, digits, underscores)")
    p.add_argument("--units", default="m", choices=["mm", "cm", "m"], help="units of the file (default m)")
    p.add_argument("--into", default="assets_user", help="folder for metadata and mesh (default assets_user)")
    p.add_argument("--decimate", type=int, default=None, help="target face count (pymeshlab quadric collapse)")
    p.add_argument("--points", type=int, default=10_000, help="model points to sample (default 10000)")
    p.add_argument("--no-clean", action="store_true", help="skip pymeshlab cleaning")
    p.set_defaults(func=_cmd_assets_import)
    p = asub.add_parser("import-bop", help="import a BOP models folder's objects as classes with BOP's ids")
    p.add_argument("models_dir", help="BOP models folder (obj_XXXXXX.ply and models_info.json, mm)")
    p.add_argument("--into", required=True, help="folder for the metadata and meshes (use it in objects.asset_dirs)")
    p.add_argument("--prefix", default=None, help="class-name prefix (default: the models folder's parent, e.g. lmo)")
    p.add_argument("--points", type=int, default=10_000, help="model points to sample per class (default 10000)")
    p.set_defaults(func=_cmd_assets_import_bop)
    p = asub.add_parser("build", help="build the procedural assets into the cache, check and measure them")
    p.add_argument("--update-meta", action="store_true", help="rewrite diameter and bbox in assets_meta/")
    p.set_defaults(func=_cmd_assets_build)

    p = sub.add_parser("poses", help="sample in-view poses for a scene and draw them")
    p.add_argument("scene", help="scene YAML")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--n", type=int, default=8, help="images to sample (default 8)")
    p.add_argument("--seed", type=int, default=None, help="override the scene's seed")
    p.set_defaults(func=_cmd_poses)

    p = sub.add_parser("render", help="render a scene into bop-webdataset shards (resumes an interrupted run)")
    p.add_argument("scene", help="scene YAML")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--images", type=int, default=None, help="override output.images")
    p.add_argument("--shard-size", type=int, default=None, help="override output.shard_size")
    p.add_argument("--renderer", choices=["blender", "mitsuba"], default=None, help="override render.renderer")
    p.add_argument("--workers", type=int, default=1,
                   help="renderer processes (default 1); with --ray, shard tasks run at once "
                   "(0: the cluster's CPUs)")  # fmt: skip
    p.add_argument("--seed", type=int, default=None, help="override the scene's seed")
    p.add_argument(
        "--ray", default=None, metavar="ADDRESS",
        help="run shard tasks on a Ray cluster: auto, ray://host:port, or local (start one here)",
    )  # fmt: skip
    p.set_defaults(func=_cmd_render)

    # check has no --on-error: it reports every bad sample (and a corrupt shard's cut-off point) and exits 1
    p = sub.add_parser("check", help="check a dataset: bounds, in-view, masks, gt_info, checksums (exit 1 on failure)")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--max-samples", type=int, default=None, help="check at most this many samples")
    p.add_argument("--min-in-view", type=float, default=None, help="in_view_fract bound (default: the config's)")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("preview", help="contact sheet of samples with projected 3D boxes and axes")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--n", type=int, default=16, help="samples to show (default 16)")
    p.add_argument("--split", default=None, help="split to show (default: every split, samples spread over them)")
    _add_on_error(p)
    p.set_defaults(func=_cmd_preview)

    p = sub.add_parser("stats", help="histograms of depth, offsets, rotations, visibility, counts")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--out", required=True, help="PNG file to write")
    _add_on_error(p)
    p.set_defaults(func=_cmd_stats)

    p = sub.add_parser("import-bop", help="read a BOP scenewise split into synthgen shards")
    p.add_argument("split_dir", help="BOP split folder (scene folders with scene_gt.json, rgb/, ...)")
    p.add_argument("--models", required=True, help="BOP models folder (models_info.json, obj_*.ply)")
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--shard-size", type=int, default=100, help="images per shard (default 100)")
    p.add_argument("--split", default="", help="write the shards into OUT/SPLIT/")
    p.set_defaults(func=_cmd_import_bop)

    p = sub.add_parser("export-bop", help="write a synthgen dataset as a BOP scenewise split")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--out", required=True, help="BOP folder to write (new or empty)")
    _add_on_error(p)
    p.set_defaults(func=_cmd_export_bop)

    p = sub.add_parser("export-coco", help="write a dataset's visible instances as COCO JSON for 2D detectors")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--out", required=True, help="COCO JSON to write; the images go to FILE_images/ beside it")
    p.add_argument("--split", default=None, help="export this split only (default: every shard)")
    p.set_defaults(func=_cmd_export_coco)

    p = sub.add_parser("render-preview", help="render a few samples of a scene and show them with their masks")
    p.add_argument("scene", help="scene YAML")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--n", type=int, default=4, help="images to render (default 4)")
    p.add_argument("--renderer", choices=["blender", "mitsuba"], default=None, help="override the scene's renderer")
    p.set_defaults(func=_cmd_render_preview)

    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `synthgen` console script."""
    from synthgen.render.base import RenderError
    from synthgen.scene.config import ConfigError
    from synthgen.scene.poses import PoseSamplingError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, PoseSamplingError, RenderError, ValueError, KeyError, FileNotFoundError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"synthgen: error: {message}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and the like
        return 0
    except KeyboardInterrupt as exc:
        print(f"synthgen: interrupted{': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
