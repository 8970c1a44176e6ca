"""A run's pictures, drawn with Pillow: the learning curve (RUN/learning_curve.png) from its log.csv, and
the evaluation's confusion matrix (RUN/eval/confusion.png) from a report's "confusion" entry.

The learning curve has two panels sharing the step axis: training losses (total, alpha-free L_pose in mm
and L_conf, each on a log scale normalised to its first value; for the two-stage PPN each of its terms,
and validation metrics in percent (with the two-stage PPN's assignment-level recalls from training,
and the 1% chance of the p99 one). `plot_heads` draws one panel per logged term on its own linear
axis with its chance level dashed (RUN/heads.png).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

__all__ = ["plot_confusion", "plot_heads", "plot_learning_curve"]

LOSS_SERIES = (("loss", "total loss", (31, 119, 180)), ("pose_mm", "L_pose (mm)", (214, 39, 40)),
               ("conf", "L_conf", (44, 160, 44)))  # fmt: skip
# The two-stage PPN's terms (train.ppn.two_stage), drawn instead when the log has them.
TWO_STAGE_SERIES = (("loss", "total loss", (31, 119, 180)), ("objectness", "objectness (focal)", (214, 39, 40)),
                    ("offset", "offset (cells)", (44, 160, 44)), ("size", "log size", (140, 86, 75)),
                    ("class", "class (CE)", (227, 119, 194)), ("rot", "rotation (CE)", (127, 127, 127)),
                    ("residual", "residual", (188, 189, 34)))  # fmt: skip
# Training-side percentages drawn in the second panel when logged: (key, label, colour), fractions in the log.
RECALL_SERIES = (("recall_p99", "recall: centre > empty p99", (214, 39, 40)),
                 ("recall_threshold", "recall: centre > threshold", (44, 160, 44)))  # fmt: skip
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


def plot_learning_curve(
    log_csv: str | Path,
    out_png: str | Path,
    size: tuple[int, int] = (900, 620),
    chance: dict[str, float] | None = None,
) -> Path:
    """Draw the curves of `log_csv` (train.run.loop's log) into `out_png`; returns the path.

    `chance` maps a logged term to its value for a network that knows nothing (e.g. "recall_p99":
    0.01): the recalls' chance is drawn dashed in the second panel (the losses' in `plot_heads`).
    """
    chance = dict(chance or {})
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
    two_stage = bool(train) and "objectness" in train[0]
    series = [(name, label, colour, _floats(train, name)) for name, label, colour in
              (TWO_STAGE_SERIES if two_stage else LOSS_SERIES)]  # fmt: skip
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
    for j, (name, label, colour) in enumerate(RECALL_SERIES):
        pts = [(s_, 100.0 * v) for s_, v in _floats(train, name)]
        xy = [(x_of(s_), bottom - (bottom - top) * v / 100.0) for s_, v in pts]
        if len(xy) > 1:
            draw.line(xy, fill=colour, width=1)
        if pts:
            draw.text((right - 260, top + 8 + 16 * j), f"{label} (train): {pts[-1][1]:.1f}", fill=colour, font=font)
        if name in chance and pts:
            _dashed(draw, left, right, bottom - (bottom - top) * chance[name], colour)
    for frac in (0.0, 0.5, 1.0):
        draw.text((30, bottom - (bottom - top) * frac - 7), f"{100 * frac:.0f}", fill=(90, 90, 90), font=font)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        s = x_lo + frac * (x_hi - x_lo)
        draw.text((x_of(s) - 10, H - 32), f"{s:.0f}", fill=(90, 90, 90), font=font)
    draw.text(((left + right) // 2 - 20, H - 18), "step", fill="black", font=font)
    out_png = Path(out_png)
    write_image_atomic(out_png, img)
    return out_png


def plot_heads(
    log_csv: str | Path,
    out_png: str | Path,
    chance: dict[str, float] | None = None,
    columns: int = 4,
    panel: tuple[int, int] = (260, 170),
) -> Path | None:
    """One panel per logged term of the training rows (all columns after "lr"/"late" excluded), each on
    its own linear axis from 0, with its chance level (`chance`, a network that knows nothing) dashed.

    Returns the path, or None when the log has no training row.
    """
    from PIL import Image, ImageDraw

    from synthgen.core.files import write_image_atomic
    from synthgen.core.fonts import load_font

    with Path(log_csv).open(newline="") as f:
        rows = list(csv.DictReader(f))
    train = [r for r in rows if r.get("kind") == "train"]
    if not train:
        return None
    skip = {"kind", "step", "epoch", "elapsed_s", "images", "lr", "late"}
    keys = [k for k in train[0] if k not in skip and _floats(train, k)]
    chance = dict(chance or {})
    pw, ph = panel
    rows_n = math.ceil(len(keys) / columns)
    img = Image.new("RGB", (columns * pw, rows_n * ph), "white")
    draw = ImageDraw.Draw(img)
    font = load_font(12)
    x_hi = max(float(r["step"]) for r in train)
    for i, key in enumerate(keys):
        ox, oy = (i % columns) * pw, (i // columns) * ph
        left, right, top, bottom = ox + 44, ox + pw - 10, oy + 22, oy + ph - 22
        pts = _floats(train, key)
        level = chance.get(key)
        y_hi = max([v for _, v in pts] + ([level] if level is not None else []) + [1e-9]) * 1.05
        draw.rectangle([left, top, right, bottom], outline=(150, 150, 150))
        draw.text((left, oy + 4), f"{key}: {pts[0][1]:.3g} -> {pts[-1][1]:.3g}", fill="black", font=font)
        draw.text((ox + 4, top - 2), f"{y_hi:.2g}", fill=(90, 90, 90), font=font)
        draw.text((ox + 4, bottom - 12), "0", fill=(90, 90, 90), font=font)
        draw.text((right - 40, bottom + 4), f"{x_hi:.0f}", fill=(90, 90, 90), font=font)

        def xy(step: float, value: float, left=left, right=right, top=top, bottom=bottom, y_hi=y_hi) -> tuple:
            return left + (right - left) * step / max(x_hi, 1.0), bottom - (bottom - top) * value / y_hi

        if len(pts) > 1:
            draw.line([xy(s_, v) for s_, v in pts], fill=(31, 119, 180), width=2)
        if level is not None:
            y = xy(0.0, level)[1]
            _dashed(draw, left, right, y, (214, 39, 40))
            draw.text((left + 4, y + 2), f"chance {level:.3g}", fill=(214, 39, 40), font=font)
    out_png = Path(out_png)
    write_image_atomic(out_png, img)
    return out_png


def _dashed(draw, x0: float, x1: float, y: float, colour: tuple[int, int, int], dash: float = 8.0) -> None:
    x = x0
    while x < x1:
        draw.line([(x, y), (min(x + dash, x1), y)], fill=colour, width=1)
        x += 2 * dash


def plot_confusion(confusion: dict, out_png: str | Path, title: str = "classification confusion") -> Path:
    """Draw a confusion matrix (train.evaluation.confusion.confusion_summary's dict) into `out_png`; returns the path.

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
