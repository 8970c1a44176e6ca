"""The one font every picture uses: Pillow's built-in one, so no system font is needed."""

from __future__ import annotations

__all__ = ["load_font"]


def load_font(size: int):
    """Pillow's built-in scalable font at `size` px (no system font needed); bitmap font without FreeType."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):  # Pillow < 10.1 or no FreeType
        return ImageFont.load_default()
