"""Loading a local PyTorch state dict file into a module, strictly, with messages that name what differs.

Shared by the trainer's networks (train.models.ppn, train.models.resnet, train.models.flownet);
nothing is ever downloaded.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import nn

__all__ = ["load_state_dict_file"]

_MAX_KEYS_LISTED = 5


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

    The file (torch.load, weights_only=True) holds a state dict (name -> tensor), bare or under a
    "state_dict" or "model" key (other entries of such a dict, e.g. "arch", are ignored). Keys
    for which `ignore` is true are dropped first. A BatchNorm `num_batches_tracked` counter the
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
        ValueError: not a PyTorch weight file, or its tensors do not match the model (the message
            lists the missing, unexpected and wrong-shape keys, at most 5 of each, and ends with `fix`).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weight file")
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except OSError:
        raise
    except Exception as err:  # a non-checkpoint file fails in many ways inside the unpickler
        raise ValueError(
            f"{path}: not a PyTorch weight file ({err.__class__.__name__}: {str(err).splitlines()[0]}); "
            f"{not_weights_hint}"
        ) from err
    if isinstance(loaded, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(loaded.get(key), Mapping):
                loaded = loaded[key]
                break
    if not isinstance(loaded, Mapping) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise ValueError(
            f"{path}: expected a state dict (name -> tensor), bare or under a 'state_dict' or 'model' key, "
            f"got {type(loaded).__name__}"
        )
    state = {k: v for k, v in loaded.items() if ignore is None or not ignore(k)}
    own = model.state_dict()
    for key, value in own.items():
        if key.endswith("num_batches_tracked") and key not in state:
            state[key] = value
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong_shape = [
        f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}"
        for k, v in own.items()
        if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or wrong_shape:
        problems = []
        for name, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shapes", wrong_shape)):
            if keys:
                more = f" and {len(keys) - _MAX_KEYS_LISTED} more" if len(keys) > _MAX_KEYS_LISTED else ""
                problems.append(f"{name} ({len(keys)}): {', '.join(keys[:_MAX_KEYS_LISTED])}{more}")
        raise ValueError(f"{path}: the weights do not match {label}: {'; '.join(problems)}. {fix}")
    model.load_state_dict(state, strict=True)
    return f"loaded {len(state)} tensors into {label} from {path}"
