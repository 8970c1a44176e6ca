"""Which mesh files are accepted: the supported suffixes, and content that matches them.

`check_source` refuses a file before any reader opens it when its suffix is unsupported
or its first bytes say it is another format (a renamed STL, binary data in an .obj), with
a message that names the fix (the right suffix, or a conversion).
"""

from __future__ import annotations

from pathlib import Path

from synthgen.assets.mesh import MeshFileNotFoundError, MeshInputError

__all__ = ["SUPPORTED_SUFFIXES", "check_source"]

SUPPORTED_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")
_FORMAT_OF_SUFFIX = {
    ".obj": ("obj",),
    ".ply": ("ply",),
    ".glb": ("glb",),
    ".gltf": ("gltf",),
    ".usd": ("usda", "usdc"),
    ".usda": ("usda",),
    ".usdc": ("usdc",),
    ".usdz": ("usdz",),
}
_FORMAT_NAMES = {
    "obj": "an OBJ (.obj)",
    "ply": "a PLY (.ply)",
    "glb": "a binary glTF (.glb)",
    "gltf": "a glTF JSON (.gltf)",
    "usda": "a USD text layer (.usda)",
    "usdc": "a USD crate (.usdc)",
    "usdz": "a zip archive (.usdz, or another zip)",
    "stl": "an STL (.stl, not supported)",
    "fbx": "an FBX (.fbx, not supported)",
    "binary": "binary data",
}
_OBJ_KEYWORDS = (b"v", b"vt", b"vn", b"f", b"o", b"g", b"s", b"usemtl", b"mtllib", b"l", b"p")


def _sniff_format(path: Path) -> str | None:
    """What the first bytes of a file say it is (a key of _FORMAT_NAMES), or None.

    Magic numbers: 'ply', 'glTF', 'PXR-USDC', '#usda', zip's 'PK\\x03\\x04', FBX's
    'Kaydara FBX Binary'; STL by 'solid ... facet' or by its binary size rule
    (84 + 50 bytes per triangle); JSON by '{'; OBJ by its line keywords. Text that is
    none of these, or an empty file, is None (the reader decides).
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(4096)
    magic = {b"ply": "ply", b"glTF": "glb", b"PXR-USDC": "usdc", b"#usda": "usda", b"PK\x03\x04": "usdz"}
    for prefix, fmt in magic.items():
        if head.startswith(prefix):
            return fmt
    if head.startswith(b"Kaydara FBX Binary"):
        return "fbx"
    if len(head) >= 84 and size == 84 + 50 * int.from_bytes(head[80:84], "little"):
        return "stl"
    text = head.lstrip()
    if text.startswith(b"solid") and b"facet" in head:
        return "stl"
    if text.startswith(b"{"):
        return "gltf"
    if b"\x00" in head:
        return "binary"
    words = [line.split()[0] for line in head.splitlines()[:-1] if line.split() and not line.startswith(b"#")]
    if words and all(w in _OBJ_KEYWORDS for w in words[:20]):
        return "obj"
    return None


def check_source(path: Path) -> Path:
    """The mesh file exists, has a supported suffix and content that matches it.

    Raises:
        MeshFileNotFoundError: no such file.
        MeshInputError: unsupported suffix, or the content is of another format (or
            binary where text is expected, or lacks the format's magic number).
    """
    path = Path(path)
    if not path.is_file():
        raise MeshFileNotFoundError(f"{path}: mesh file not found (check the path)")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshInputError(
            f"{path}: unsupported mesh format {path.suffix!r} (supported: {', '.join(SUPPORTED_SUFFIXES)}); "
            "convert it, e.g. to .ply or .obj with MeshLab, Blender or trimesh"
        )
    found, expected = _sniff_format(path), _FORMAT_OF_SUFFIX[suffix]
    if found in expected:
        return path
    if found in (None, "binary") and expected[0] in ("ply", "glb", "usdc", "usdz"):
        raise MeshInputError(
            f"{path}: not {_FORMAT_NAMES[expected[0]]} file (it lacks the format's magic number): "
            "the file is damaged or of another format; export it again"
        )
    if found is None:
        return path  # text the sniffer does not know: the reader decides
    if found == "binary":
        raise MeshInputError(
            f"{path}: binary content, but {suffix} is a text format: the file is damaged or of another "
            "format; export it again"
        )
    right = next((sfx for sfx, fmts in _FORMAT_OF_SUFFIX.items() if fmts == (found,)), None)
    fix = f"rename it to {path.stem}{right}" if right else "convert it to one of " + ", ".join(SUPPORTED_SUFFIXES)
    raise MeshInputError(f"{path}: the content is {_FORMAT_NAMES[found]} file, not {suffix}: {fix}")
