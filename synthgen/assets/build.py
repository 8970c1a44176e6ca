"""Build the procedural built-in assets, check them, and keep assets_meta/ truthful."""

from __future__ import annotations

from collections.abc import Iterator

from synthgen.assets.measure import bounding_box, check_watertight, mesh_diameter
from synthgen.assets.registry import load_registry, parse_metadata, write_metadata

__all__ = ["build_builtin_assets"]


def build_builtin_assets(update_meta: bool = False, tolerance: float = 1e-6) -> Iterator[str]:
    """Build every procedural class into the cache and compare it with its metadata.

    Yields one report line per class. With update_meta the measured diameter and bbox
    are written back into assets_meta/; without it a mismatch larger than `tolerance`
    (metres) raises ValueError naming the file, so stale metadata cannot go unnoticed.
    """
    registry = load_registry()
    for info in registry:
        if info.builder is None:
            continue
        mesh = registry.mesh(info.name)
        check_watertight(mesh, info.name)
        vertices, faces = mesh.welded()
        diameter = mesh_diameter(vertices)
        bbox_min, bbox_size = bounding_box(vertices)
        stale = abs(diameter - info.diameter) > tolerance or any(
            abs(a - b) > tolerance for a, b in zip(bbox_size, info.bbox_size, strict=True)
        )
        status = "ok"
        if stale and update_meta:
            import yaml

            fields = yaml.safe_load(info.meta_path.read_text())
            fields["diameter"] = round(diameter, 9)
            fields["bbox"] = {"min": [round(x, 9) for x in bbox_min], "size": [round(x, 9) for x in bbox_size]}
            write_metadata(info.meta_path, fields)
            parse_metadata(info.meta_path)
            status = "metadata updated"
        elif stale:
            raise ValueError(
                f"{info.meta_path}: diameter/bbox: stored {info.diameter:.6f} m, built mesh measures "
                f"{diameter:.6f} m (run `synthgen assets build --update-meta`)"
            )
        yield (
            f"{info.name:<18} {len(faces):>6} faces  diameter {1000 * diameter:6.2f} mm  "
            f"size {' x '.join(f'{1000 * s:.1f}' for s in bbox_size)} mm  watertight  {status}"
        )
