"""Every file a stage reads is one of its declared DVC deps (traced with an audit hook in the e2e project)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

# Read by every stage or by the tooling, never a result input: params (declared per key), the MLflow store
# (tracking only), dvc.lock (the DVC md5 of an input, for the MLflow run's provenance only), the code (declared per
# stage as src/... deps, not traced here) and the train stage's own resumable checkpoint.
ALWAYS_ALLOWED = (
    "params.yaml",
    "mlflow.db",
    "mlruns/",
    "dvc.lock",
    "src/",
    "stages/",
    "checkpoints/",
    ".dvc/",
    ".git/",
)


def _stage_of(argv: list[str], lock: dict) -> tuple[str, dict]:
    for name, st in lock["stages"].items():
        if st["cmd"].split()[1:] == argv:
            return name, st
    raise AssertionError(f"no dvc.lock stage runs {argv}")


def undeclared_reads(record: dict, stage: dict, root: Path) -> list[str]:
    """Files under root that a stage process read and that no dep, out or allowed path covers."""
    declared = [d["path"] for d in stage.get("deps", [])] + [o["path"] for o in stage.get("outs", [])]
    bad = []
    for path in record["read"]:
        try:
            rel = Path(path).resolve().relative_to(root.resolve()).as_posix()
        except ValueError:
            continue  # outside the project: libraries, /proc, temporary files
        if rel.startswith(ALWAYS_ALLOWED) or any(rel == d or rel.startswith(d.rstrip("/") + "/") for d in declared):
            continue
        bad.append(rel)
    return bad


@pytest.mark.slow
def test_every_file_a_stage_reads_is_a_declared_dep(project):
    root = project["dir"]
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    records = [json.loads(p.read_text()) for p in project["audit"]]
    stage_records = [r for r in records if Path(r["cwd"]).resolve() == root.resolve()]
    seen = set()
    for r in stage_records:
        name, stage = _stage_of(r["argv"], lock)
        seen.add(name.split("@")[0])
        assert undeclared_reads(r, stage, root) == [], f"{name} reads undeclared files"
    # every kind of stage was traced, and each one read some data; the train stage's workers were traced too
    assert any(r.get("worker") and r["argv"][0] == "stages/train.py" for r in stage_records)
    assert seen == {
        "generate",
        "gt_violation",
        "train",
        "register",
        "sample",
        "sample_uniform",
        "sample_nearest",
        "evaluate",
        "warmstart",
        "time_to_solution",
        "report",
    }
    for r in stage_records:
        if r.get("worker"):
            continue  # a stage's worker process (e.g. an NLP solver's) may read nothing in the project
        inside = [
            Path(p).resolve().relative_to(root.resolve()).as_posix()
            for p in r["read"]
            if Path(p).resolve().is_relative_to(root.resolve())
        ]
        assert [p for p in inside if not p.startswith(ALWAYS_ALLOWED)], f"{r['argv']} read no data at all"


def test_the_tracer_catches_an_undeclared_read(tmp_path):
    stage = {"deps": [{"path": "data/tabletop"}, {"path": "stages/x.py"}], "outs": [{"path": "tables/x.json"}]}
    record = {
        "read": [
            str(tmp_path / "data/tabletop/problems.parquet"),
            str(tmp_path / "params.yaml"),
            str(tmp_path / "metrics/sample/test/tabletop/vanilla-0.json"),
            "/usr/lib/libc.so",
            str(tmp_path / "data/tabletop2/x.parquet"),
        ]
    }
    assert undeclared_reads(record, stage, tmp_path) == [
        "metrics/sample/test/tabletop/vanilla-0.json",
        "data/tabletop2/x.parquet",
    ]
