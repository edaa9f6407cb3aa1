"""Atomic writers (every output goes to a temporary name first, then is renamed into place) and checked readers.

A bad input file (missing, corrupt, or of the wrong shape) raises InputError; its message names the file and the
DVC stage that writes it (`producer`), so a stage script stops with one line that says what to re-run.
"""

from __future__ import annotations

import io as _io
import json
import os
import re
import sys
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

# The columns the stage that writes each Parquet file puts in it, by file name (a reader checks them: a missing or
# renamed column is named at once, not as a KeyError or AttributeError deep inside the stage).
SAMPLE_COLUMNS = ("problem_id", "method", "model_seed", "sample_idx", "x", "violation")
COLUMNS = {
    "problems.parquet": ("problem_id", "split", "obstacles"),
    "solutions.parquet": ("problem_id", "x"),
    "attempts.parquet": ("problem_id", "success", "violation", "objective"),
    "curve.parquet": ("t", "mean"),
}

_OUTPUT = re.compile(r"(?<![\w.-])((?:data|gt|models|samples|tables|metrics|checkpoints)/[\w./-]*[\w])")
_SAMPLE = re.compile(r"(?:^|/)(?:metrics/sample|samples)/(val|test)/([\w]+)/([a-z_]+?)(?:-(\d+))?\.(?:parquet|json)$")


def producer(path: str | Path) -> str | None:
    """The DVC stage that writes a project path (e.g. data/tabletop/problems.parquet -> generate@tabletop), or None.

    Sample files name their own stage: samples/<split>/<problem>/<variant>[_guided][_proj]-<seed>.parquet ->
    sample@<problem>-<variant>-<seed>-<split>, and a baseline's <arm>[_proj].parquet -> sample_<arm>@<problem>-<split>
    (uniform, nearest).
    """
    p = Path(path).as_posix()
    if m := _SAMPLE.search(p):
        split, problem, arm, seed = m.groups()
        base = arm.removesuffix("_proj").removesuffix("_guided")
        return f"sample@{problem}-{base}-{seed}-{split}" if seed else f"sample_{base}@{problem}-{split}"
    for pattern, stage in (
        (r"(?:^|/)data/(\w+)(?:/|$)", "generate@{}"),
        (r"(?:^|/)gt/(\w+)(?:/|$)", "gt_violation@{}"),
        (r"(?:^|/)(?:models|checkpoints)/(\w+)(?:/|$)", "train@{}"),
        (r"(?:^|/)tables/test/(\w+)/warmstart\.parquet$", "warmstart@{}"),
    ):
        if m := re.search(pattern, p):
            return stage.format(m.group(1))
    if m := re.search(r"(?:^|/)tables/(val|test)/(\w+)(?:/|$)", p):
        return f"evaluate@{m.group(2)}-{m.group(1)}"
    return None


def rerun_hint(path: str | Path) -> str:
    """'re-run its stage: dvc repro <stage>' for a project output (plain 'dvc repro' when no stage is known)."""
    stage = producer(path)
    return f"re-run its stage: dvc repro {stage}" if stage else "re-run the stage that writes it: dvc repro"


class InputError(ValueError):
    """A bad input file (missing, corrupt, or not what the stage that writes it writes); the message names it.

    When the message names a project output (data/..., models/..., samples/...) and no stage to re-run, str()
    adds the stage that writes the first such path (producer), so every reader's message says what to do.
    """

    def __str__(self) -> str:
        msg = super().__str__()
        if "dvc repro" in msg or "\n" in msg:
            return msg
        m = _OUTPUT.search(msg)
        return f"{msg} ({rerun_hint(m.group(1))})" if m and producer(m.group(1)) else msg


class DataError(InputError):
    """A data file that does not hold what the generate stage writes (columns, dimensions, finite numbers)."""


def expected_columns(path: str | Path) -> tuple[str, ...]:
    """The columns a Parquet output must hold, by its name and place (COLUMNS; SAMPLE_COLUMNS under samples/)."""
    path = Path(path)
    if "samples" in path.parts:
        return SAMPLE_COLUMNS
    return COLUMNS.get(path.name, ())


def problem_columns(problem) -> list[str]:
    """The columns of problems.parquet that hold a problem's parameters (its Problem.param_columns: goal, obstacles)."""
    import numpy as np

    return list(problem.param_columns(np.zeros((0, problem.param_dim))))


def check_columns(path: str | Path, names, required) -> None:
    """Raise DataError naming the file, the missing columns and those it holds, unless every required one is there."""
    missing = [c for c in required if c not in names]
    if missing:
        raise DataError(f"{path}: lacks columns {missing} (it holds {list(names)}); {rerun_hint(path)}")


def check_archive(path: str | Path) -> None:
    """Raise DataError naming a zip-format file (a torch model file) that is damaged: a member fails its CRC.

    torch.load reads such a file without checking its checksums, so a model file corrupted in place (not cut)
    would load and sample NaNs; a file that is not a zip is left to its loader to name.
    """
    import zipfile

    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        return
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise DataError(f"{path}: a damaged archive ({err}); {rerun_hint(path)}") from None
    if bad is not None:
        raise DataError(f"{path}: damaged: its part {bad} fails its checksum; {rerun_hint(path)}")


def read_parquet(path: str | Path, columns=None, *, exclude=(), required=()):
    """pandas.read_parquet (without the `exclude` columns), raising DataError that names the file and its stage.

    Args:
        required: columns the caller needs, besides those the file's writer always writes (expected_columns).
    Raises:
        DataError: the file is missing, not readable Parquet (truncated, overwritten, corrupt pages), or lacks a
            column: the message names it and the stage to re-run.
    """
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} not found ({rerun_hint(path)})")
    try:
        names = pq.read_schema(path).names
        check_columns(path, names, dict.fromkeys((*expected_columns(path), *required)))
        if exclude:
            columns = [c for c in (columns or names) if c not in exclude]
        return pd.read_parquet(path, columns=columns)
    except (OSError, ValueError, EOFError, pa.ArrowException) as err:
        if isinstance(err, DataError):
            raise
        why = str(err).replace(f"Could not open Parquet input source '{path}': ", "")  # pyarrow names it too
        why = (why.splitlines() or [type(err).__name__])[0]
        raise DataError(f"{path}: not a readable Parquet file ({why}); {rerun_hint(path)}") from None


def read_json(path: str | Path):
    """json.loads of a file, raising DataError that names the file and its stage when it is missing or not JSON."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} not found ({rerun_hint(path)})")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: not valid JSON ({err}); {rerun_hint(path)}") from None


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


def rewrite_generated(path: str | Path, edit, *, check: bool, stale: str) -> int:
    """Rewrite a file's generated block(s) with edit(text) -> new text (the README's `make readme` commands).

    Args:
        edit: the whole text in, the text with its blocks regenerated out; ValueError names what is missing.
        check: only compare, write nothing.  stale: what --check logs when the file differs, after its path.
    Returns:
        0 (written, or already up to date), 1 (check: it differs), 2 (edit raised ValueError: logged).
    """
    import logging

    log, path = logging.getLogger(__name__), Path(path)
    text = path.read_text(encoding="utf-8")
    try:
        new = edit(text)
    except ValueError as err:
        log.error("%s: %s", path, err)
        return 2
    if new != text and check:
        log.error("%s: %s", path, stale)
    elif new != text:
        write_bytes_atomic(new.encode("utf-8"), path)
    return int(new != text and check)
