"""Run identity without MLflow: the git commit and dirty flag, the pipeline id, flattened params, the process age."""

from __future__ import annotations

import hashlib
import os
import subprocess
import time
from pathlib import Path

_IMPORTED_AT = time.perf_counter()  # the fall-back origin of process_age_s where /proc is absent
_MAIN: list[tuple[float, float]] = []  # (process age, perf_counter) when the stage's main began: mark_main


def mark_main() -> None:
    """Note that this process's imports are done and its stage's main begins (runtime.run_stage calls it)."""
    _MAIN[:] = [(process_age_s(), time.perf_counter())]


def main_mark() -> tuple[float, float] | None:
    """(the process's age, perf_counter) when mark_main ran, or None."""
    return _MAIN[0] if _MAIN else None


def process_age_s() -> float:
    """Wall seconds since this process started (its start-up so far, when called before any work).

    From /proc/self/stat's start time (Linux); elsewhere the seconds since this module was imported, an
    underestimate by the interpreter's own start.
    """
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            return max(0.0, float(f.read().split()[0]) - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _IMPORTED_AT


def git_commit(root: Path | None = None) -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root or Path.cwd(), capture_output=True, text=True, timeout=10
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def git_dirty(root: Path | None = None) -> str:
    """'true' when tracked files differ from the commit, 'false' when not, 'unknown' outside git."""
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root or Path.cwd(),
            capture_output=True,
            text=True,
            timeout=10,
        )
        return "unknown" if out.returncode else str(bool(out.stdout.strip())).lower()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def pipeline_id() -> str:
    """TRAJDIFF_PIPELINE_ID if set (the Makefile sets one per `make run`), else the DVC experiment
    name (set by `dvc exp run`) or commit + hash of the working directory's params.yaml."""
    if os.environ.get("TRAJDIFF_PIPELINE_ID"):
        return os.environ["TRAJDIFF_PIPELINE_ID"]
    params = Path("params.yaml")
    digest = hashlib.sha1(params.read_bytes() if params.exists() else b"").hexdigest()[:10]
    prefix = os.environ.get("DVC_EXP_NAME") or git_commit(Path.cwd())[:10]
    return f"{prefix}-{digest}"


def flatten(d: dict, prefix: str = "") -> dict[str, object]:
    """{'a': {'b': 1}} -> {'a.b': 1}."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out
