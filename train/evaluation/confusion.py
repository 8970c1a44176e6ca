"""The classification confusion matrix of a multi-class run, classes ordered so each parent/child pair is adjacent.

True class (rows) against the class the method predicts at the instance (columns): the prediction the
classification accuracy counts (train.evaluation.evaluate, module docstring: train.method.Method.predicted_classes;
PPN: the class with the highest confidence at the instance's centre cell). The matched detection's own
class cannot serve: an instance is only ever matched to a detection of its own class.

Class names of the form BASE_parent / BASE_child (the toy animals: giraffe_parent, giraffe_child) form a
pair; the parent<->child confusion is summarised per pair. The picture is drawn by train.evaluation.plot.plot_confusion.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["class_order", "confusion_matrix", "confusion_summary", "parent_child_pairs"]

_PAIR_NAME = re.compile(r"^(?P<base>.+)_(?P<role>parent|child)$")


def _pair_key(name: str) -> tuple[str, int]:
    """(group, rank): BASE and 0 for BASE_parent, BASE and 1 for BASE_child, (name, 0) otherwise."""
    m = _PAIR_NAME.match(name)
    if m is None:
        return name, 0
    return m.group("base"), 0 if m.group("role") == "parent" else 1


def class_order(names: Sequence[str], obj_ids: Mapping[str, int] | None = None) -> list[str]:
    """The distinct `names`, each parent directly followed by its child (the method's Table 3.10 order).

    Groups (a pair, or a single class) are ordered by their smallest obj_id when `obj_ids` names one
    for every class of the group (the built-ins then come out as in Table 3.10: giraffe, zebra, lion,
    elephant, tiger, rhino), else by name; within a pair, parent first.
    """
    groups: dict[str, list[str]] = {}
    for name in dict.fromkeys(names):
        groups.setdefault(_pair_key(name)[0], []).append(name)

    def group_key(base: str) -> tuple[int, float, str]:
        ids = [obj_ids[n] for n in groups[base] if obj_ids is not None and n in obj_ids]
        if obj_ids is not None and len(ids) == len(groups[base]):
            return 0, float(min(ids)), base
        return 1, 0.0, base

    return [n for base in sorted(groups, key=group_key) for n in sorted(groups[base], key=lambda n: _pair_key(n)[1])]


def parent_child_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """(BASE_parent, BASE_child) for every BASE whose parent and child are both in `names`, in `names` order."""
    present = set(names)
    pairs = []
    for name in dict.fromkeys(names):
        base, rank = _pair_key(name)
        if rank == 0 and name != base and f"{base}_child" in present:
            pairs.append((name, f"{base}_child"))
    return pairs


def confusion_matrix(
    true_names: Sequence[str], predicted_names: Sequence[str | None], classes: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Counts of (true class, predicted class) over instances.

    Args:
        true_names: (N,) each instance's class. predicted_names: (N,) the predicted class, None when
            the method predicted none. classes: the row and column order (every name must be in it).

    Returns:
        (counts (C, C) int64, rows true and columns predicted; unpredicted (C,) int64 per true class).

    Raises:
        ValueError: lengths differ or a name is not in `classes`.
    """
    if len(true_names) != len(predicted_names):
        raise ValueError(f"true and predicted names differ in length: {len(true_names)} and {len(predicted_names)}")
    index = {name: i for i, name in enumerate(classes)}
    counts = np.zeros((len(classes), len(classes)), np.int64)
    unpredicted = np.zeros(len(classes), np.int64)
    for true, pred in zip(true_names, predicted_names, strict=True):
        for name in (true, pred):
            if name is not None and name not in index:
                raise ValueError(f"class {name!r} is not one of the confusion matrix's classes {list(classes)}")
        if pred is None:
            unpredicted[index[true]] += 1
        else:
            counts[index[true], index[pred]] += 1
    return counts, unpredicted


def _share(part: int, whole: int) -> float | None:
    return 100.0 * part / whole if whole else None


def confusion_summary(records: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The report's "confusion" entry from per-instance records, None for fewer than two classes.

    Uses the records that carry ``predicted_class`` (a class name, or None: no prediction); their
    ``class_name`` is the true class, ``obj_id`` (optional) orders the classes (:func:`class_order`).

    Returns:
        ``{"classes": [name, ...], "counts": [[int]] (rows true, columns predicted), "unpredicted": [int],
        "parent_child": [{"parent", "child", "n_parent", "n_child", "parent_as_child", "child_as_parent"}]}``,
        the shares in percent of the true class's instances (None for a class without instances).
    """
    recs = [r for r in records if "predicted_class" in r]
    if not recs:
        return None
    true = [str(r["class_name"]) for r in recs]
    pred = [None if r["predicted_class"] is None else str(r["predicted_class"]) for r in recs]
    ids = {str(r["class_name"]): int(r["obj_id"]) for r in recs if r.get("obj_id") is not None}
    classes = class_order(true + [p for p in pred if p is not None], ids)
    if len(classes) < 2:
        return None
    counts, unpredicted = confusion_matrix(true, pred, classes)
    index = {name: i for i, name in enumerate(classes)}
    totals = counts.sum(axis=1) + unpredicted
    pairs = []
    for parent, child in parent_child_pairs(classes):
        p, c = index[parent], index[child]
        pairs.append({
            "parent": parent,
            "child": child,
            "n_parent": int(totals[p]),
            "n_child": int(totals[c]),
            "parent_as_child": _share(int(counts[p, c]), int(totals[p])),
            "child_as_parent": _share(int(counts[c, p]), int(totals[c])),
        })  # fmt: skip
    return {
        "classes": classes,
        "counts": counts.tolist(),
        "unpredicted": unpredicted.tolist(),
        "parent_child": pairs,
    }
