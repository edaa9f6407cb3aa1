"""Content digests: sha256 of files, directory trees, tensors and sources, and a path's DVC md5 from dvc.lock."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

_CHUNK = 1 << 20


def file_sha256(path) -> str:
    """sha256 hex digest of a file's bytes, read in 1 MiB chunks (never the whole file at once).

    Args:
        path: the file.
    Returns:
        64 hex characters.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _tree_files(root: Path) -> list[Path]:
    """The files under a directory, sorted, without the temporary files of the atomic writer."""
    return sorted(p for p in root.rglob("*") if p.is_file() and ".tmp" not in p.name)


def tree_sha256(path) -> str:
    """sha256 of a file, or of a directory: over the sorted (relative path, file sha256) pairs of its files.

    Args:
        path: a file or a directory.
    Returns:
        64 hex characters.
    """
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    h = hashlib.sha256()
    for f in _tree_files(path):
        h.update(f"{f.relative_to(path).as_posix()}\0{file_sha256(f)}\n".encode())
    return h.hexdigest()


def sources_sha256(paths: Iterable, *, root) -> str:
    """sha256 over the Python source files of `paths` (files or directories), named relative to `root`.

    Args:
        paths: files or directories (their *.py files, recursively).  root: the names are taken relative to it.
    Returns:
        64 hex characters.
    """
    root, files = Path(root), set()
    for p in map(Path, paths):
        files.update(p.rglob("*.py") if p.is_dir() else [p])
    h = hashlib.sha256()
    for f in sorted(files):
        name = f.relative_to(root).as_posix() if f.is_relative_to(root) else f.name
        h.update(f"{name}\0{file_sha256(f)}\n".encode())
    return h.hexdigest()


def tensors_sha256(*tensors) -> str:
    """sha256 over tensors' dtypes, shapes and bytes (None counts as an empty slot).

    Args:
        *tensors: torch tensors (any device) or None.
    Returns:
        64 hex characters.
    """
    h = hashlib.sha256()
    for t in tensors:
        if t is None:
            h.update(b"none\n")
            continue
        a = t.detach().cpu().contiguous()
        h.update(f"{a.dtype}{tuple(a.shape)}\n".encode())
        try:
            h.update(a.numpy().tobytes())
        except TypeError:  # a dtype numpy lacks (bfloat16): its float32 values
            h.update(a.float().numpy().tobytes())
    return h.hexdigest()


def _size_and_mtime(path: Path) -> tuple[int, int, float]:
    """(total bytes, number of files, latest mtime) of a file or directory tree."""
    files = [path] if path.is_file() else _tree_files(path)
    stats = [f.stat() for f in files]
    return sum(s.st_size for s in stats), len(stats), max((s.st_mtime for s in stats), default=0.0)


def _load_lock(lock: Path) -> dict:
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    return yaml.load(lock.read_text(), Loader=loader) or {}


def dvc_lock_md5(path, *, lock="dvc.lock") -> str | None:
    """The md5 DVC recorded for `path` as an output of the stage that wrote it, if it is still current.

    Only an `outs` entry is trusted (DVC rewrites it when that stage has run; a consumer's `deps` entry
    dates from the consumer's last run), and only if the path's size and file count match the entry and no
    file under it is newer than dvc.lock (a file changed outside `dvc repro` falls back to the caller's hash).

    Args:
        path: a file or directory, relative to the project root (as dvc.lock names it).  lock: dvc.lock's path.
    Returns:
        DVC's md5 (directories end in ".dir"), or None when no current entry exists.
    """
    path, lock = Path(path), Path(lock)
    if not lock.exists() or not path.exists():
        return None
    try:
        stages = _load_lock(lock).get("stages", {})
    except Exception:  # an unreadable lock file only costs the shortcut
        return None
    want = path.as_posix()
    for stage in stages.values():
        for out in stage.get("outs", []) or []:
            if out.get("path") != want or not out.get("md5"):
                continue
            size, nfiles, mtime = _size_and_mtime(path)
            fresh = mtime <= lock.stat().st_mtime and out.get("size", size) == size
            fresh = fresh and (not path.is_dir() or out.get("nfiles", nfiles) == nfiles)
            return out["md5"] if fresh else None
    return None


def input_digest(path, *, lock="dvc.lock") -> dict:
    """Provenance of one input path: its DVC md5 when dvc.lock has a current one, else its sha256.

    Args:
        path: a file or directory, relative to the project root.  lock: dvc.lock's path.
    Returns:
        {"path", "digest" (at most 36 characters, MLflow's limit), "kind" ("dvc-md5" or "sha256"), "sha256"
        (the full hash, only for kind sha256), "size", "nfiles"}.
    """
    path = Path(path)
    size, nfiles, _ = _size_and_mtime(path)
    found = {"path": path.as_posix(), "size": size, "nfiles": nfiles}
    md5 = dvc_lock_md5(path, lock=lock)
    if md5 is not None:
        return {**found, "digest": md5, "kind": "dvc-md5"}
    full = tree_sha256(path)
    return {**found, "digest": full[:32], "kind": "sha256", "sha256": full}
