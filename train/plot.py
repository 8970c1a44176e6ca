"""A run's pictures, drawn with Pillow: the learning curve (RUN/learning_curve.png) from its log.csv, and
the evaluation's confusion matrix (RUN/eval/confusion.png) from a report's "confusion" entry.

The learning curve has two panels sharing the step axis: training losses (total, alpha-free L_pose in mm
and L_conf, each on a log scale normalised to its first value) and validation metrics in percent.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

__all__ = ["plot_confusion", "plot_learning_curve"]

LOSS_SERIES = (("loss", "total loss", (31, 119, 180)), ("pose_mm", "L_pose (mm)", (214, 39, 40)),
               ("conf", "L_conf", (44, 160, 44)))  # fmt: skip
VAL_SERIES = (("add_s_10pct", "ADD(-S) <10% d", (148, 103, 189)), ("add_s_auc", "ADD(-S) AUC", (255, 127, 14)),
              ("proj2d_5px", "2D-Proj <5 px", (23, 190, 207)))  # fmt: skip


def _floats(rows: list[dict[str, str]], key: str) -> list[tuple[float, float]]:
    out = []
    for r in rows:
        try:
            out.append((float(r["step"]), float(r[key])))
        except (ValueError, KeyError, TypeError):
            continue
    return out


def plot_learning_curve(log_csv: str | Path, out_png: str | Path, size: tuple[int, int] = (900, 620)) -> Path:
    """Draw the curves of `log_csv` (train.loop's log) into `out_png`; returns the path."""
    from PIL import Image, ImageDraw

    from synthgen.core.files import write_image_atomic
    from synthgen.core.fonts import load_font

    with Path(log_csv).open(newline="") as f:
        rows = list(csv.DictReader(f))
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    W, H = size
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    font = load_font(13)
    steps = [float(r["step"]) for r in rows] or [0.0, 1.0]
    x_lo, x_hi = 0.0, max(max(steps), 1.0)
    left, right = 70, W - 20
    panels = [(30, H // 2 - 30), (H // 2 + 20, H - 40)]

    def x_of(step: float) -> float:
        return left + (right - left) * (step - x_lo) / (x_hi - x_lo)

    def frame(top: int, bottom: int, title: str) -> None:
        draw.rectangle([left, top, right, bottom], outline=(120, 120, 120))
        draw.text((left, top - 18), title, fill="black", font=font)

    # Losses: log10 of value / first value, so the three share an axis.
    top, bottom = panels[0]
    frame(top, bottom, "training losses (log scale, relative to the first logged value)")
    series = [(name, label, colour, _floats(train, name)) for name, label, colour in LOSS_SERIES]
    logs = [math.log10(v / pts[0][1]) for _, _, _, pts in series if pts and pts[0][1] > 0 for _, v in pts if v > 0]
    y_lo, y_hi = (min(logs + [0.0]), max(logs + [0.0])) if logs else (-1.0, 0.0)
    if y_hi - y_lo < 1e-6:
        y_lo -= 1
    for i, (_, label, colour, pts) in enumerate(series):
        if not pts or pts[0][1] <= 0:
            continue
        xy = [(x_of(s), bottom - (bottom - top) * (math.log10(v / pts[0][1]) - y_lo) / (y_hi - y_lo))
              for s, v in pts if v > 0]  # fmt: skip
        if len(xy) > 1:
            draw.line(xy, fill=colour, width=2)
        draw.text(
            (right - 220, top + 8 + 16 * i), f"{label}: {pts[0][1]:.3g} -> {pts[-1][1]:.3g}", fill=colour, font=font
        )
    for frac in (0.0, 0.5, 1.0):
        y = bottom - (bottom - top) * frac
        draw.text((8, y - 7), f"x{10 ** (y_lo + frac * (y_hi - y_lo)):.2g}", fill=(90, 90, 90), font=font)

    # Validation metrics, percent.
    top, bottom = panels[1]
    frame(top, bottom, "validation (percent)")
    for i, (name, label, colour) in enumerate(VAL_SERIES):
        pts = _floats(val, name)
        xy = [(x_of(s), bottom - (bottom - top) * v / 100.0) for s, v in pts]
        if len(xy) > 1:
            draw.line(xy, fill=colour, width=2)
        for x, y in xy:
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        last = f"{pts[-1][1]:.1f}" if pts else "-"
        draw.text((left + 8, top + 8 + 16 * i), f"{label}: {last}", fill=colour, font=font)
    for frac in (0.0, 0.5, 1.0):
        draw.text((30, bottom - (bottom - top) * frac - 7), f"{100 * frac:.0f}", fill=(90, 90, 90), font=font)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        s = x_lo + frac * (x_hi - x_lo)
        draw.text((x_of(s) - 10, H - 32), f"{s:.0f}", fill=(90, 90, 90), font=font)
    draw.text(((left + right) // 2 - 20, H - 18), "step", fill="black", font=font)
    out_png = Path(out_png)
    write_image_atomic(out_png, img)
    return out_png


def plot_confusion(confusion: dict, out_png: str | Path, title: str = "classification confusion") -> Path:
    """Draw a confusion matrix (train.confusion.confusion_summary's dict) into `out_png`; returns the path.

    Rows are the true classes, columns the predicted ones, in the dict's order (each parent beside its
    child); a last column "none" counts instances without a prediction when there are any. Each cell
    shows its count and its share of the row (percent), shaded by that share; the diagonal is blue,
    the rest red, and a frame joins each parent/child pair's 2 x 2 block.
    """
    from PIL import Image, ImageDraw

    from synthgen.core.files import write_image_atomic
    from synthgen.core.fonts import load_font

    classes = list(confusion["classes"])
    counts = [list(map(int, row)) for row in confusion["counts"]]
    unpredicted = [int(v) for v in confusion.get("unpredicted", [0] * len(classes))]
    columns = classes + (["none"] if any(unpredicted) else [])
    rows = [row + ([u] if any(unpredicted) else []) for row, u in zip(counts, unpredicted, strict=True)]
    font, small = load_font(13), load_font(11)
    cell = 58
    label_w = 8 + 7 * max(len(c) for c in columns)
    left, top = label_w + 24, 48 + label_w
    W, H = left + cell * len(columns) + 20, top + cell * len(classes) + 40
    img = Image.new("RGB", (W, H), "white")
    draw = ImageDraw.Draw(img)
    draw.text((10, 8), f"{title} (rows: true class, columns: predicted; count and % of the row)", fill="black",
              font=font)  # fmt: skip
    # Column labels, rotated to read bottom-up above their column.
    for j, name in enumerate(columns):
        label = Image.new("RGB", (label_w, 18), "white")
        ImageDraw.Draw(label).text((2, 2), name, fill="black", font=small)
        label = label.rotate(90, expand=True)
        img.paste(label, (left + j * cell + (cell - 18) // 2, top - label_w - 6))
    draw.text((left, H - 28), "predicted", fill=(90, 90, 90), font=font)
    for i, (name, row) in enumerate(zip(classes, rows, strict=True)):
        total = sum(row)
        y = top + i * cell
        draw.text((8, y + cell // 2 - 7), name, fill="black", font=small)
        for j, n in enumerate(row):
            share = n / total if total else 0.0
            x = left + j * cell
            base = (31, 119, 180) if i == j else (214, 39, 40)
            fill = tuple(round(255 - (255 - c) * share) for c in base)
            draw.rectangle([x, y, x + cell, y + cell], fill=fill, outline=(200, 200, 200))
            ink = "white" if share > 0.55 else "black"
            draw.text((x + 6, y + 10), str(n), fill=ink, font=font)
            draw.text((x + 6, y + 32), f"{100 * share:.0f}%" if total else "-", fill=ink, font=small)
    index = {name: k for k, name in enumerate(classes)}
    for pair in confusion.get("parent_child", []):
        k = min(index[pair["parent"]], index[pair["child"]])
        x, y = left + k * cell, top + k * cell
        draw.rectangle([x, y, x + 2 * cell, y + 2 * cell], outline="black", width=2)
    out_png = Path(out_png)
    write_image_atomic(out_png, img)
    return out_png
