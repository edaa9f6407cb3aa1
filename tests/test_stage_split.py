"""Val and test have their own sample stages: a val-only sweep never reads or writes a test file.

The static check reads the pipeline through DVC's API (every stage upstream of evaluate@<problem>-val); the sweep
runs `dvc exp run -S sampling.guidance.tabletop=... evaluate@tabletop-val` on a copy of the smoke project, with
the audit hook (tests/audit/sitecustomize.py) recording every file each stage process reads, and compares md5,
inode and mtime of every test file before and after.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
import yaml
from conftest import BIN, ROOT
from conftest import run_cmd as _run

TEST_SIDE = ("samples/test/", "tables/test/", "metrics/sample/test/")


def _upstream(root: Path, target: str):
    from dvc.repo import Repo

    with Repo(str(root)) as repo:
        return [(s.addressing, [str(d.def_path) for d in s.deps], [str(o.def_path) for o in s.outs])
                for s in repo.stage.collect(target, with_deps=True)]  # fmt: skip


@pytest.mark.parametrize("problem", ["tabletop", "twocar"])
def test_no_val_side_stage_declares_a_test_file(problem):
    stages = _upstream(ROOT, f"evaluate@{problem}-val")
    names = {name for name, _, _ in stages}
    assert f"sample_uniform@{problem}-val" in names and f"sample@{problem}-constrained-0-val" in names
    for name, deps, outs in stages:
        assert not name.endswith("-test") and not name.startswith(("warmstart", "report")), name
        touched = [p for p in deps + outs if p.startswith(TEST_SIDE) or p in ("samples", "tables", "metrics")]
        assert touched == [], f"{name} declares test files {touched}"


def _test_files(root: Path) -> dict[str, tuple[str, int, int]]:
    """Every file under the test-side folders: (md5, inode, mtime_ns); a rewrite with the same bytes shows too."""
    out = {}
    for top in TEST_SIDE:
        for f in sorted((root / top).rglob("*")):
            if f.is_file():
                st = f.stat()
                out[f.relative_to(root).as_posix()] = (
                    hashlib.md5(f.read_bytes()).hexdigest(),
                    st.st_ino,
                    st.st_mtime_ns,
                )
    return out


@pytest.mark.slow
def test_a_val_sweep_leaves_every_test_file_untouched(project, tmp_path):
    proj = tmp_path / "proj"
    shutil.copytree(project["dir"], proj, symlinks=True)
    audit = tmp_path / "audit"
    audit.mkdir()
    env = dict(project["env"], TRAJDIFF_AUDIT_DIR=str(audit))
    env.pop("TRAJDIFF_PIPELINE_ID", None)
    before = _test_files(proj)
    assert any(k.startswith("samples/test/tabletop/constrained-0") for k in before)
    assert any(k.startswith("tables/test/tabletop/") for k in before)
    w = yaml.safe_load((proj / "params.yaml").read_text())["sampling"]["guidance"]["tabletop"]
    cmd = [str(BIN / "dvc"), "exp", "run", "-n", "val-sweep", "-S", f"sampling.guidance.tabletop={w + 1}"]
    log = _run([*cmd, "evaluate@tabletop-val"], proj, env)
    ran = {line.split("'")[1] for line in log.splitlines() if line.startswith("Running stage '")}
    assert {"sample@tabletop-constrained-0-val", "sample@tabletop-vanilla-0-val", "evaluate@tabletop-val"} <= ran
    assert not [s for s in ran if s.endswith("-test") or s.startswith(("warmstart", "report"))], ran
    assert _test_files(proj) == before  # not rewritten (inode, mtime), not changed (md5)
    records = [json.loads(p.read_text()) for p in audit.glob("*.json")]
    assert any(r["argv"][:2] == ["stages/sample.py", "--problem"] for r in records)  # the hook saw the stages
    read = [
        Path(p).relative_to(proj).as_posix()
        for r in records
        for p in r["read"]
        if Path(p).is_relative_to(proj) and Path(p).relative_to(proj).as_posix().startswith(TEST_SIDE)
    ]
    assert read == [], f"val-side stages opened test files: {read}"
    val_table = json.loads((proj / "tables/val/tabletop/table1.json").read_text())
    assert val_table["split"] == "val"
    assert os.path.exists(proj / "samples/val/tabletop/constrained_guided_proj-0.parquet")
