"""Run identity without MLflow: the git commit and dirty flag, the pipeline id, flattened params."""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path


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
