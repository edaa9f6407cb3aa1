"""Deferred MLflow logging: a stage's run kept as a journal entry and replayed into the store by one flusher.

Importing MLflow and opening its store costs a stage process about 2 s (more on a slow machine), every stage, on
the critical path of `dvc repro`. With a local sqlite store (the project's own, or MLFLOW_TRACKING_URI=sqlite:...)
a stage run is instead recorded here, with no MLflow import: its tags, params, inputs' digests, metrics, the
artifacts (hard links, so a rerun that replaces the file does not change what was logged) and its start and end
times. At the run's end the entry lands as <store>.pending/<id>.json and a detached flusher process (`python -m
trajdiff.infra.tracking`) replays every pending entry, oldest first (`flush` here, tracking.replay there), one
flusher at a time (an flock), while DVC goes on with the next stage.

Nothing is lost on failure: an entry leaves the pending folder only once its run is in the store; a failed replay
keeps it (and the entries after it, in order) for the next flush and says why in <store>.pending/flush.log.
Whoever reads the store for a whole pipeline flushes first and waits (tracking.pipeline_timing, `make run`,
`make ui`, `python -m trajdiff.infra.tracking`). TRAJDIFF_MLFLOW_LOGGING=direct logs live instead, as a remote
tracking server always is.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from trajdiff.infra.digests import input_digest
from trajdiff.infra.runinfo import flatten

logger = logging.getLogger(__name__)
MODES = ("deferred", "direct")
_IDS = itertools.count()


def logging_mode(uri: str) -> str:
    """'deferred' for a local sqlite store unless TRAJDIFF_MLFLOW_LOGGING=direct; 'direct' for any other store."""
    mode = os.environ.get("TRAJDIFF_MLFLOW_LOGGING", "deferred").strip().lower() or "deferred"
    if mode not in MODES:
        raise SystemExit(f"TRAJDIFF_MLFLOW_LOGGING must be one of {MODES}, got {mode!r}")
    return mode if pending_dir(uri) is not None else "direct"


def pending_dir(uri: str) -> Path | None:
    """<the sqlite file>.pending for a sqlite:/// store URI (sqlite:////abs/path or sqlite:///relative/path, as
    SQLAlchemy reads them); None for any other store."""
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri.removeprefix("sqlite:///").split("?")[0] + ".pending")


def store_uri(pending: Path) -> str:
    """The sqlite store whose pending folder this is (pending_dir's inverse): an entry replays into the store it
    waits beside, wherever the project that wrote it was copied or moved since."""
    return f"sqlite:///{str(pending).removesuffix('.pending')}"


def finite_metrics(metrics: dict, ts: int, step: int) -> list[list]:
    """[[key, value, timestamp ms, step], ...] of every finite number of a (nested) metrics dict."""
    return [
        [k, float(v), ts, step]
        for k, v in flatten(metrics).items()
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    ]


def series_metrics(rows: list[dict], ts: int, step_key: str = "step") -> list[list]:
    """The metric histories of {'step': s, name: value, ...} rows, as finite_metrics' items."""
    return [
        [k, float(v), ts, int(r[step_key])]
        for r in rows
        for k, v in r.items()
        if k != step_key and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    ]


def input_records(paths: Iterable) -> list[dict]:
    """Each existing path's digests.input_digest() with its resolved path ("source"); missing paths are skipped."""
    return [{**input_digest(p), "source": str(p.resolve())} for p in map(Path, paths) if p.exists()]


class JournalRun:
    """A stage run recorded for a later replay: the methods of tracking.StageRun, no MLflow import."""

    run_id = None  # known once replayed: a deferred run has no id while its stage runs

    def __init__(self, uri: str, entry: dict):
        self.dir = pending_dir(uri)
        self.id = f"{time.time_ns():020d}-{os.getpid()}-{next(_IDS)}"
        self.entry = {"id": self.id, "uri": uri, "metrics": [], "artifacts": [], "inputs": [], **entry}
        self.entry["start_ms"] = int(time.time() * 1000)

    def log_metrics(self, metrics: dict, step: int | None = None) -> None:
        self.entry["metrics"] += finite_metrics(metrics, int(time.time() * 1000), step or 0)

    def log_series(self, rows: list[dict], step_key: str = "step") -> None:
        self.entry["metrics"] += series_metrics(rows, int(time.time() * 1000), step_key)

    def set_tags(self, tags: dict) -> None:
        self.entry["tags"].update({k: str(v) for k, v in tags.items()})

    def log_inputs(self, paths: Iterable, *, context: str) -> list[dict]:
        found = input_records(paths)
        self.entry["inputs"] += found
        self.entry["input_context"] = context
        return found

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Keep the file or folder as it is now (hard links where the file system allows, else copies)."""
        path = Path(path)
        if not path.exists():
            return
        dst = self.dir / self.id / str(len(self.entry["artifacts"])) / path.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            shutil.copytree(path, dst, copy_function=_link_or_copy)
        else:
            _link_or_copy(path, dst)
        self.entry["artifacts"].append([str(dst.relative_to(self.dir / self.id)), artifact_path])

    def close(self, status: str) -> Path:
        """Write the entry (atomically: the flusher takes only whole .json files) and start a flusher."""
        self.entry.update(status=status, end_ms=int(time.time() * 1000))
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".{self.id}.tmp"
        tmp.write_text(json.dumps(self.entry))
        path = tmp.replace(self.dir / f"{self.id}.json")
        spawn_flusher(self.dir)
        return path


def _link_or_copy(src, dst) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def spawn_flusher(pending: Path) -> None:
    """A detached `python -m trajdiff.infra.tracking --pending <dir>`: it outlives the stage and never holds DVC."""
    with open(pending / "flush.log", "a") as log:
        subprocess.Popen(
            [sys.executable, "-m", "trajdiff.infra.tracking", "--pending", str(pending)],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # not in the stage's process group: DVC's Ctrl-C or kill does not cut a replay
        )


def flush(pending: Path, replay: Callable[[dict, Path], str], *, wait: bool = True, timeout_s: float = 600.0) -> int:
    """Replay every pending entry of one store, oldest first, and remove each once its run is in the store.

    `replay(entry, its artifacts' folder)` puts one entry's run into the store (tracking.replay: this module never
    imports MLflow).
    One flusher at a time (an flock on <pending>/.lock): with wait, block until the one running ends (at most
    timeout_s), then replay what it left; without, return 0 at once when another holds it.
    Returns:
        how many entries were replayed.
    Raises:
        RuntimeError: an entry could not be replayed (it and the later entries stay pending); TimeoutError.
    """
    if not pending.is_dir():
        return 0
    with open(pending / ".lock", "a") as lock:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    return 0
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{pending}: another flusher held the lock for {timeout_s:.0f} s") from None
                time.sleep(0.1)
        done = 0
        while entries := sorted(pending.glob("*.json")):
            for path in entries:
                try:
                    entry = {**json.loads(path.read_text()), "uri": store_uri(pending)}
                    replay(entry, pending / path.stem)
                except (Exception, SystemExit) as err:  # noqa: BLE001 - kept for the next flush, and said
                    raise RuntimeError(
                        f"{path}: not replayed into MLflow ({type(err).__name__}: {err}); it stays pending for the "
                        f"next flush (`python -m trajdiff.infra.tracking`); remove it to drop that run"
                    ) from err
                shutil.rmtree(pending / path.stem, ignore_errors=True)
                path.unlink()
                done += 1
        return done
