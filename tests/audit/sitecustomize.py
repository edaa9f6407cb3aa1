"""Test-only: with TRAJDIFF_AUDIT_DIR set, a stage process (python stages/<name>.py) records the files it reads.

A process that a stage spawns (multiprocessing, e.g. the train stage's workers) records its reads as the stage's.

Python-level opens come from an audit hook (sys.addaudithook, PEP 578); Parquet reads happen in Arrow's C++
code, so pyarrow.parquet's readers are wrapped to record their paths too. At exit the process writes
<TRAJDIFF_AUDIT_DIR>/<pid>.json: {"argv", "cwd", "read"}. tests/test_stage_deps.py compares them with dvc.lock.
"""

import json
import os
import sys

_DIR = os.environ.get("TRAJDIFF_AUDIT_DIR")
_ARGV = list(getattr(sys, "orig_argv", []))
_STAGE = None  # the stage command this process runs for: its own, or its parent stage's (a spawned worker)
if _DIR and len(_ARGV) > 1 and _ARGV[1].startswith("stages/"):
    _STAGE = _ARGV[1:]
    os.environ["TRAJDIFF_AUDIT_STAGE"] = json.dumps(_STAGE)  # inherited by the stage's worker processes
elif _DIR and "--multiprocessing-fork" in _ARGV and os.environ.get("TRAJDIFF_AUDIT_STAGE"):
    _STAGE = json.loads(os.environ["TRAJDIFF_AUDIT_STAGE"])
if _STAGE is not None:
    import atexit

    _read: set[str] = set()

    def _note(path) -> None:
        # A relative name opened against a directory fd (os.open(..., dir_fd=...), e.g. in shutil) carries no
        # directory in the event: only names that are files here are recorded.
        if isinstance(path, (str, bytes, os.PathLike)):
            full = os.path.abspath(os.fsdecode(path))
            if os.path.isfile(full):
                _read.add(full)

    def _hook(event, args):
        if event == "open" and args:
            mode, flags = (args[1] if len(args) > 1 else None), (args[2] if len(args) > 2 else 0)
            writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
                mode is None and isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)
            )
            if not writing:
                _note(args[0])

    sys.addaudithook(_hook)
    import pyarrow.parquet as _pq

    def _wrap(fn):
        def reader(source, *a, **kw):
            _note(source)
            return fn(source, *a, **kw)

        return reader

    _pq.read_table, _pq.read_schema = _wrap(_pq.read_table), _wrap(_pq.read_schema)

    @atexit.register
    def _dump() -> None:
        with open(os.path.join(_DIR, f"{os.getpid()}.json"), "w") as f:
            json.dump({"argv": _STAGE, "worker": _STAGE != _ARGV[1:], "cwd": os.getcwd(), "read": sorted(_read)}, f)
