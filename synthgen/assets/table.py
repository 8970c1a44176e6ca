"""The class table and class-name groups, as `synthgen assets list|show` and the demo print them."""

from __future__ import annotations

from synthgen.assets.mesh import AssetMesh
from synthgen.assets.registry import AssetRegistry

__all__ = ["NAME_GROUPS", "class_table", "labelled_meshes", "resolve_names"]

NAME_GROUPS = ("all", "toys")


def class_table(registry: AssetRegistry) -> list[str]:
    """The class table as text lines: header, rule, one row per class (by id), then the count.

    Columns: id, name, display name, diameter (mm), bbox size (mm), symmetry kind, and the
    builder or mesh file the class comes from.
    """
    header = f"{'id':>4}  {'name':<18} {'display name':<18} {'diameter':>10}  {'size (mm)':<18} {'symmetry':<10} source"
    lines = [header, "-" * len(header)]
    for info in registry:
        size = " x ".join(f"{1000 * s:.1f}" for s in info.bbox_size)
        sym = "discrete" if info.symmetries_discrete else "continuous" if info.symmetries_continuous else "none"
        lines.append(
            f"{info.class_id:>4}  {info.name:<18} {info.display_name:<18} {1000 * info.diameter:>7.1f} mm  "
            f"{size:<18} {sym:<10} {info.builder or info.mesh_path}"
        )
    lines.append(f"{len(registry)} classes")
    return lines


def resolve_names(registry: AssetRegistry, names: list[str]) -> list[str]:
    """Class names with the groups expanded: "all" (every class), "toys" (the animal builders).

    Raises:
        KeyError: an unknown class name; the message lists the known ones.
    """
    groups = {
        "all": registry.names(),
        "toys": [n for n in registry.names() if (registry.get(n).builder or "").startswith("animal:")],
    }
    out: list[str] = []
    for n in names:
        out += groups.get(n, [n])
    for n in out:
        registry.get(n)
    return out


def labelled_meshes(registry: AssetRegistry, names: list[str]) -> list[tuple[str, AssetMesh]]:
    """(label, mesh) pairs for a turntable sheet; label "Display name [name]", meshes in metres."""
    return [(f"{registry.get(n).display_name} [{n}]", registry.mesh(n)) for n in names]
