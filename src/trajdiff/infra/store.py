"""The project's own MLflow store (mlflow.db, mlruns/): where it is, and a moved or copied one pointed at its own
artifacts. sqlite3 only: no MLflow import, so a stage checks its store in milliseconds before it writes anything."""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

from trajdiff.infra.config import project_root

logger = logging.getLogger(__name__)
EXPERIMENT = os.environ.get("TRAJDIFF_MLFLOW_EXPERIMENT", "trajdiff")


def tracking_uri(root: Path | None = None) -> str:
    """MLFLOW_TRACKING_URI if set, else an absolute sqlite store at the project root."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path(root or project_root()).resolve() / 'mlflow.db'}"


def local_path(uri: str) -> Path | None:
    """The directory of a file: URI or plain path; None for remote stores (s3:, http:, ...)."""
    if uri.startswith("file:"):
        from urllib.parse import unquote, urlparse

        return Path(unquote(urlparse(uri).path))
    return None if "://" in uri else Path(uri)


def artifact_root() -> str:
    """Where the project's own store keeps artifacts: <project>/mlruns."""
    return (project_root() / "mlruns").as_uri()


def relocate_store(old_root: Path) -> bool:
    """Point the project's own mlflow.db, moved or copied with the project, at this project's mlruns.

    The store keeps absolute artifact locations (experiment, runs, model versions): every text value that starts
    with the old <project>/mlruns (as a path or a file: URI) is rewritten to start with this project's, so the
    artifacts that moved with the project are found and new ones land here, not in the old (or the original)
    project. Returns False (nothing changed) when the store is not the project's own sqlite file.
    """
    import sqlite3

    db = project_root() / "mlflow.db"
    if tracking_uri() != f"sqlite:///{db}" or not db.exists():
        return False
    new_root = project_root() / "mlruns"
    pairs = [(old_root.as_uri(), new_root.as_uri()), (str(old_root), str(new_root))]
    with contextlib.closing(sqlite3.connect(db, timeout=30)) as con, con:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        for table in tables:
            cols = [r[1] for r in con.execute(f'PRAGMA table_info("{table}")') if "CHAR" in r[2] or "TEXT" in r[2]]
            for col, (old, new) in ((c, pair) for c in cols for pair in pairs):
                con.execute(
                    f'UPDATE "{table}" SET "{col}" = ? || substr("{col}", ?) WHERE substr("{col}", 1, ?) = ? '
                    f'AND (length("{col}") = ? OR substr("{col}", ?, 1) = "/")',
                    (new, len(old) + 1, len(old), old, len(old), len(old) + 1),
                )
    logger.warning("mlflow.db came from %s: its artifact locations now point to %s", old_root.parent, new_root)
    return True


def outside_message(uri: str, location: str) -> str:
    return (
        f"experiment {EXPERIMENT!r} in {uri} keeps its artifacts at {location}, outside this project "
        f"({project_root()}): use a new experiment (TRAJDIFF_MLFLOW_EXPERIMENT=<name>) or move mlflow.db aside"
    )


def check_store() -> None:
    """Before a stage writes anything: the project's own sqlite store (MLFLOW_TRACKING_URI unset) keeps its
    artifacts in this project. A store moved or copied with the project (artifacts at <old project>/mlruns) is
    pointed at this one's mlruns; one that keeps them anywhere else stops the stage with one line. Read with
    sqlite3 (no MLflow import); other stores are checked when the stage's run opens (stage_run).

    Raises:
        SystemExit: the store's experiment keeps its artifacts outside this project.
    """
    import sqlite3

    db = project_root() / "mlflow.db"
    if os.environ.get("MLFLOW_TRACKING_URI") or not db.is_file():
        return
    try:
        with contextlib.closing(sqlite3.connect(db, timeout=30)) as con:
            row = con.execute("SELECT artifact_location FROM experiments WHERE name = ?", (EXPERIMENT,)).fetchone()
    except sqlite3.Error:
        return  # no experiment table yet, or not an MLflow store: stage_run says what is wrong
    where = local_path(row[0]) if row else None
    if where is None or where.resolve().is_relative_to(project_root()):
        return
    if where.name == "mlruns" and relocate_store(where):
        return
    raise SystemExit(f"mlflow: {outside_message(tracking_uri(), row[0])}")
