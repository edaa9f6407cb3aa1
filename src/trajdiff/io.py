"""Atomic writers (every output goes to a temporary name first, then is renamed into place) and checked readers."""

from __future__ import annotations

import io as _io
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


class InputError(ValueError):
    """A bad input file (missing, corrupt, or not what the stage that writes it writes); the message names it."""


class DataError(InputError):
    """A data file that does not hold what the generate stage writes (columns, dimensions, finite numbers)."""


def read_parquet(path: str | Path, columns=None, *, exclude=()):
    """pandas.read_parquet (without the `exclude` columns), raising DataError that names the file when it is missing
    or not readable Parquet."""
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} not found (run the stage that writes it: dvc repro)")
    try:
        if exclude:
            columns = [c for c in (columns or pq.read_schema(path).names) if c not in exclude]
        return pd.read_parquet(path, columns=columns)
    except (OSError, ValueError, pa.ArrowException) as err:
        why = str(err).replace(f"Could not open Parquet input source '{path}': ", "")  # pyarrow names it too
        raise DataError(f"{path}: not a readable Parquet file ({why})") from None


def read_json(path: str | Path):
    """json.loads of a file, raising DataError that names the file when it is missing or not valid JSON."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} not found (run the stage that writes it: dvc repro)")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: not valid JSON ({err})") from None


@contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path next to `path`; on success it is renamed onto `path`, on failure removed.

    The one way this project writes a file: a reader (or a killed run) never sees a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(data: bytes, path: str | Path) -> Path:
    """Write raw bytes (e.g. a PNG) atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_parquet(table: pa.Table, path: str | Path) -> Path:
    """Write a Parquet file atomically (deterministic bytes for the same table)."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return Path(path)


def write_json(obj, path: str | Path) -> Path:
    """Write JSON atomically, keys sorted, NaN rejected."""
    return write_bytes_atomic((json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode(), path)


def write_torch(obj, path: str | Path) -> Path:
    """torch.save atomically. Serialised in memory first, so the bytes do not depend on the file name
    (torch names the zip's top folder after the file it writes to), and with every string interned, so they do
    not depend on which equal strings were one object either (pickle writes a repeated object as a reference:
    a state loaded from a checkpoint would otherwise pickle differently from the same state built afresh)."""
    import torch

    buf = _io.BytesIO()
    torch.save(_interned(obj), buf)
    return write_bytes_atomic(buf.getvalue(), path)


def _interned(obj):
    """obj with every str (keys and values, in nested dicts, lists and tuples) replaced by its interned copy."""
    if type(obj) is str:
        return sys.intern(obj)
    if isinstance(obj, dict):
        out = type(obj)((_interned(k), _interned(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):  # a torch state dict's per-module versions
            out._metadata = _interned(obj._metadata)
        return out
    if type(obj) in (list, tuple):
        return type(obj)(_interned(v) for v in obj)
    return obj


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically (fixed metadata, so bytes are stable), then close it."""
    import matplotlib.pyplot as plt

    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return write_bytes_atomic(buf.getvalue(), path)


def new_figure(*args, **kwargs):
    """A matplotlib figure on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.figure(*args, **kwargs)
