"""Checkpoint and model files: atomic writes, weights-only loading, discarding stale checkpoints."""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import torch

from ..io import write_torch


class UnsafeModelFileError(ValueError):
    """A checkpoint or model file holds more than dicts, lists, numbers and tensors (it could run code)."""


def save_checkpoint(path, state) -> Path:
    """torch.save `state` atomically: a reader never sees a partial file."""
    return write_torch(state, path)


def load_checkpoint(path, *, map_location="cpu"):
    """Load a checkpoint or model file with torch's weights-only unpickler.

    Our files hold only dicts, lists, strings, numbers and tensors, so nothing in them may execute code
    when loaded; a file that needs more (a crafted pickle, say) is refused, naming the file.
    Raises:
        UnsafeModelFileError: the file is not a weights-only torch file.
    """
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        raise UnsafeModelFileError(f"{path}: refused to load: not a weights-only torch file ({err})") from None


def discard_stale_checkpoint(path, config_hash: str) -> bool:
    """Keep `path` for resuming only if it loads and was written for `config_hash`; else delete it with a warning.

    Also removes the temporary files a kill during a write leaves behind.
    Returns:
        True when the checkpoint is kept (the run resumes from it).
    """
    path = Path(path)
    for tmp in path.parent.glob(f".{path.name}.tmp*"):
        tmp.unlink(missing_ok=True)
    if not path.exists():
        return False
    try:
        found = load_checkpoint(path).get("extra_state", {}).get("config_hash")
    except Exception as err:  # corrupt, truncated or unsafe: never block training on it
        warnings.warn(f"discarding unreadable checkpoint {path}: {err}", stacklevel=2)
        path.unlink()
        return False
    if found != config_hash:
        path.unlink()  # written for another configuration: start afresh
        return False
    return True
