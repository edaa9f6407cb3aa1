"""Checkpoint and model files: atomic writes, weights-only loading, resume keys, discarding stale checkpoints."""

from __future__ import annotations

import pickle
import warnings
import zipfile
from pathlib import Path

import torch

from trajdiff.infra.digests import file_sha256, sources_sha256, tensors_sha256
from trajdiff.infra.io import InputError, write_torch

PACKAGE = Path(__file__).resolve().parents[1]  # src/trajdiff
# the sources a trained model depends on (package-relative)
TRAINING_CODE = ("diffusion", "modeling/models.py", "problems", "modeling/training.py")
KEY_PARTS = ("params", "data", "curve", "code")  # the parts of a resume key, in the order a warning names them


class ModelFileError(InputError):
    """A checkpoint or model file that cannot be loaded (truncated, corrupt, or not a torch file)."""


class UnsafeModelFileError(ModelFileError):
    """A checkpoint or model file holds more than dicts, lists, numbers and tensors (it could run code)."""


def save_checkpoint(path, state) -> Path:
    """torch.save `state` atomically: a reader never sees a partial file."""
    return write_torch(state, path)


def load_checkpoint(path, *, map_location="cpu", mmap: bool = False):
    """Load a checkpoint or model file with torch's weights-only unpickler.

    Our files hold only dicts, lists, strings, numbers and tensors, so nothing in them may execute code
    when loaded; a file that needs more (a crafted pickle, say) is refused, naming the file. mmap=True maps the
    file instead of reading it: only the tensors used are read (a model file's EMA weights are half of it).
    Raises:
        UnsafeModelFileError: the file is not a weights-only torch file.
        ModelFileError: the file is missing, truncated or corrupt.
    """
    try:
        mmap = mmap and zipfile.is_zipfile(path)  # anything else gets the plain load's reason for refusing it
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:  # torch's text explains how to load it unsafely: keep only its reason
        why = next((ln.split("error:", 1)[1] for ln in str(err).splitlines() if "WeightsUnpickler error:" in ln), "")
        why = why.split(" Please use ")[0].strip()
        why = f" ({why})" if why else ""
        raise UnsafeModelFileError(f"{path}: refused to load: not a weights-only torch file{why}") from None
    except FileNotFoundError:
        raise ModelFileError(f"{path} not found") from None
    except (OSError, EOFError, RuntimeError) as err:
        why = str(err).split(". ")[0]
        raise ModelFileError(f"{path}: cannot be loaded: truncated or not a torch file ({why})") from None


def training_code_sha256(extra=()) -> str:
    """sha256 of the training code: src/trajdiff/diffusion/, models.py, problems/ and training.py (+ `extra` files).

    Args:
        extra: more source files, e.g. a plugin problem's module outside the package.
    Returns:
        64 hex characters.
    """
    return sources_sha256([PACKAGE / p for p in TRAINING_CODE] + [Path(e) for e in extra], root=PACKAGE)


def resume_key(*, params: str, data, curve=None, code: str | None = None) -> dict[str, str]:
    """The key a training checkpoint is resumed under: one content hash per part it depends on.

    Args:
        params: the hash of the run's configuration (models.config_hash).
        data: the training tensors (x_train, y_train, x_val, y_val; None allowed) whose sha256 is the data part.
        curve: the ground-truth violation curve file the loss reads, or None when the loss reads none.
        code: the training code's sha256 (default: training_code_sha256()).
    Returns:
        {"params", "data", "curve", "code"}: strings ("none" for a curve not used).
    """
    return {
        "params": params,
        "data": tensors_sha256(*data),
        "curve": file_sha256(curve) if curve is not None else "none",
        "code": code if code is not None else training_code_sha256(),
    }


def _differing_parts(found: dict, key: dict) -> list[str]:
    names = [k for k in KEY_PARTS if k in key or k in found] + sorted((set(key) | set(found)) - set(KEY_PARTS))
    return [k for k in names if found.get(k) != key.get(k)]


def discard_stale_checkpoint(path, key) -> bool:
    """Keep `path` for resuming only if it loads and was written under `key`; else delete it with a warning.

    A checkpoint written under another key (other params, data, curve or code) is deleted with a warning that
    names the parts that differ, and the run starts afresh. Also removes the temporary files a kill during a
    write leaves behind.
    Args:
        path: the checkpoint file.
        key: resume_key()'s dict (compared with extra_state["resume_key"]), or a bare configuration hash
            (compared with extra_state["config_hash"], the format before resume keys).
    Returns:
        True when the checkpoint is kept (the run resumes from it).
    """
    path = Path(path)
    for tmp in path.parent.glob(f".{path.name}.tmp*"):
        tmp.unlink(missing_ok=True)
    if not path.exists():
        return False
    try:
        extra = load_checkpoint(path).get("extra_state") or {}
    except Exception as err:  # corrupt, truncated or unsafe: never block training on it
        why = str(err) if str(path) in str(err) else f"{path}: {err}"  # our loader's errors name the file
        warnings.warn(f"discarding unreadable checkpoint {why}", stacklevel=2)
        path.unlink()
        return False
    found = extra.get("resume_key") if isinstance(key, dict) else {"params": extra.get("config_hash")}
    if not isinstance(found, dict):
        why = "it has no resume key (written by an older version)"
    else:
        differ = _differing_parts(found, key if isinstance(key, dict) else {"params": key})
        why = f"its {' / '.join(differ)} differ" if differ else ""
    if why:
        path.unlink()  # written for other inputs: start afresh
        warnings.warn(f"discarding checkpoint {path}: {why}; training starts afresh", stacklevel=2)
        return False
    return True
