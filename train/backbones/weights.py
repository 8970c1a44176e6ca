"""Reading local PyTorch files (weights and checkpoints) with torch.load(weights_only=True), and loading
state dicts strictly, with messages that name the file and what differs.

Shared by the trainer's networks (train.ppn.network, train.backbones.resnet, train.backbones.flownet),
the run folder's checkpoints (train.run.run_folder) and e2e's source runs (train.e2e);
nothing is ever downloaded. Every problem with a file is a WeightFileError (a ValueError) whose
message starts with the file:

    unreadable     "PATH: truncated or not a PyTorch file (...)": empty, cut short, random bytes
    refused        "PATH: holds pickled Python objects that torch.load(weights_only=True) refuses
                   (numpy.ndarray, ...)": a file of an older trainer, or of another program
    mismatched     "PATH: the weights do not match LABEL (file vs model): missing keys (N): ...;
                   unexpected keys (N): ...; shapes (N): KEY (file shape) vs model (model shape)"
"""

from __future__ import annotations

import pickle
import re
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

__all__ = [
    "WeightFileError",
    "check_state_dict",
    "load_checked_state",
    "load_state_dict_file",
    "read_torch_file",
    "state_dict_mismatches",
]

_MAX_KEYS_LISTED = 5


class WeightFileError(ValueError):
    """A weight or checkpoint file that cannot be read, or that does not fit the model; the message
    names the file, what is wrong and what to do."""


class _StateHolder(Protocol):
    def state_dict(self) -> Mapping[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> Any: ...


def read_torch_file(
    path: str | Path,
    *,
    kind: str = "weight file",
    fix: str = "give a state dict saved with torch.save",
    refused_fix: str | None = None,
    map_location: str | torch.device = "cpu",
) -> Any:
    """torch.load(path, weights_only=True), every failure turned into a WeightFileError naming the file.

    Args:
        path: the file.
        kind: what the file should be, for messages ("weight file", "checkpoint").
        fix: the end of the message for an unreadable file: what the user should do.
        refused_fix: the end of the message for a file holding pickled objects that weights_only
            refuses (default: re-save its state dict alone, if the file is trusted).
        map_location: where the tensors go (torch.load's).

    Returns:
        What the file holds: tensors, and dicts / lists / tuples of them and of plain Python values.

    Raises:
        FileNotFoundError: no such file.
        WeightFileError: the file is empty, cut short or not a PyTorch file ("truncated or not a
            PyTorch file"), or holds Python objects weights_only refuses (listed).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such {kind}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except OSError:
        raise
    except Exception as err:  # a damaged file fails in many ways inside the zip reader and the unpickler
        refused = _refused_globals(path, err)
        if refused:
            listed = ", ".join(refused[:_MAX_KEYS_LISTED])
            more = f" and {len(refused) - _MAX_KEYS_LISTED} more" if len(refused) > _MAX_KEYS_LISTED else ""
            if refused_fix is None:
                refused_fix = (
                    "if you trust where it came from, re-save its tensors alone: "
                    f"torch.save(torch.load({str(path)!r}, weights_only=False)['state_dict'], 'clean.pt') "
                    "(the key holding the state dict may differ), and give clean.pt"
                )
            raise WeightFileError(
                f"{path}: holds pickled Python objects that torch.load(weights_only=True) refuses "
                f"({listed}{more}); not a {kind} of plain tensors: {refused_fix}"
            ) from None
        raise WeightFileError(
            f"{path}: truncated or not a PyTorch file ({_unreadable_reason(path, err)}); not a PyTorch {kind}: {fix}"
        ) from None


def _refused_globals(path: Path, err: Exception) -> list[str]:
    """The Python globals (classes, functions) a weights_only load refused, or [] when that is not the failure."""
    if not isinstance(err, pickle.UnpicklingError) or "Unsupported global" not in str(err):
        return []
    if zipfile.is_zipfile(path):
        try:
            found = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        except Exception:  # the archive is damaged past the pickle: name what the load itself saw
            found = []
        if found:
            return sorted(found)
    return re.findall(r"Unsupported global: GLOBAL (\S+)", str(err))


def _unreadable_reason(path: Path, err: Exception) -> str:
    """Why torch.load could not read the file, in words (its own messages are long and suggest weights_only=False)."""
    size = path.stat().st_size
    if size == 0:
        return "the file is empty"
    with path.open("rb") as fh:
        head = fh.read(2)
    if head == b"PK":
        return f"{size} bytes: a zip archive cut short or damaged"
    if isinstance(err, EOFError):
        return f"{size} bytes: the data ends early"
    return f"{size} bytes: neither PyTorch's zip format nor its older pickle format ({err.__class__.__name__})"


def state_dict_mismatches(own: Mapping[str, torch.Tensor], state: Mapping[str, Any]) -> list[str]:
    """What keeps `state` from loading strictly into a module whose state dict is `own`, one part per kind.

    Returns:
        [] when every key matches in name and shape; else up to three parts, "missing keys (N): ...",
        "unexpected keys (N): ..." and "shapes (N): KEY (file shape) vs model (model shape), ...", each
        listing at most 5 keys and counting the rest.
    """
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong_shape = [
        f"{k} {_shape(state[k])} vs model {tuple(v.shape)}"
        for k, v in own.items()
        if k in state and _shape(state[k]) != tuple(v.shape)
    ]
    problems = []
    for name, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shapes", wrong_shape)):
        if keys:
            more = f" and {len(keys) - _MAX_KEYS_LISTED} more" if len(keys) > _MAX_KEYS_LISTED else ""
            problems.append(f"{name} ({len(keys)}): {', '.join(keys[:_MAX_KEYS_LISTED])}{more}")
    return problems


def _shape(value: Any) -> tuple[int, ...] | str:
    return tuple(value.shape) if isinstance(value, torch.Tensor) else f"not a tensor ({type(value).__name__})"


def check_state_dict(
    own: Mapping[str, torch.Tensor], state: Mapping[str, Any], path: str | Path, *, label: str, fix: str
) -> None:
    """Raise a WeightFileError unless `state` (read from `path`) loads strictly into a module whose state dict is `own`.

    Raises:
        WeightFileError: "PATH: the weights do not match LABEL (file vs model): " and the mismatches
            (state_dict_mismatches), ending with `fix`.
    """
    problems = state_dict_mismatches(own, state)
    if problems:
        raise WeightFileError(f"{path}: the weights do not match {label} (file vs model): {'; '.join(problems)}. {fix}")


def load_checked_state(target: _StateHolder, state: Any, path: str | Path, *, label: str, fix: str) -> None:
    """`target.load_state_dict(state)` (a module or a train.registry Method) after check_state_dict; nothing
    changes unless the whole state matches.

    Raises:
        WeightFileError: `state` is no mapping, or its keys or shapes differ (listed).
    """
    if not isinstance(state, Mapping):
        raise WeightFileError(f"{path}: expected a state dict (name -> tensor), got {type(state).__name__}. {fix}")
    check_state_dict(target.state_dict(), state, path, label=label, fix=fix)
    target.load_state_dict(state)


def load_state_dict_file(
    model: nn.Module,
    path: str | Path,
    *,
    label: str,
    fix: str,
    ignore: Callable[[str], bool] | None = None,
    not_weights_hint: str = "give a state dict saved with torch.save",
) -> str:
    """Load a local PyTorch state dict file into `model` strictly; nothing is ever downloaded.

    The file (read_torch_file: torch.load, weights_only=True) holds a state dict (name -> tensor), bare
    or under a "state_dict" or "model" key (other entries of such a dict, e.g. "arch", are ignored).
    Keys for which `ignore` is true are dropped first. A BatchNorm `num_batches_tracked` counter the
    file lacks (checkpoints older than PyTorch 0.4.1) keeps the model's value; every other key
    must match in name and shape. Nothing changes unless the whole file matches.

    Args:
        model: the module to fill.
        path: the weight file.
        label: what the model is, for messages ("ResNet18 width=0.25").
        fix: the end of a mismatch message: what the user should do.
        ignore: a predicate on the file's keys, for tensors deliberately left out of the model.
        not_weights_hint: the end of the message for a file that is no PyTorch weight file.

    Returns:
        A one-line description of what was loaded, for the log.

    Raises:
        FileNotFoundError: no such file.
        WeightFileError (a ValueError): truncated or not a PyTorch file, pickled objects weights_only
            refuses, or tensors that do not match the model (the message lists the missing,
            unexpected and wrong-shape keys, at most 5 of each, and ends with `fix`).
    """
    path = Path(path)
    loaded = read_torch_file(path, kind="weight file", fix=not_weights_hint)
    if isinstance(loaded, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(loaded.get(key), Mapping):
                loaded = loaded[key]
                break
    if not isinstance(loaded, Mapping) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise WeightFileError(
            f"{path}: expected a state dict (name -> tensor), bare or under a 'state_dict' or 'model' key, "
            f"got {type(loaded).__name__}"
        )
    state = {k: v for k, v in loaded.items() if ignore is None or not ignore(k)}
    own = model.state_dict()
    for key, value in own.items():
        if key.endswith("num_batches_tracked") and key not in state:
            state[key] = value
    check_state_dict(own, state, path, label=label, fix=fix)
    model.load_state_dict(state, strict=True)
    return f"loaded {len(state)} tensors into {label} from {path}"
