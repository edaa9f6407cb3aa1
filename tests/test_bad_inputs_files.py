"""A corrupt or wrongly shaped pipeline file stops every stage that reads it with one line naming the file and the
stage to re-run, before any output is written; a `trajdiff solve` request too large for memory is refused.

The cases are benchmarks/bad_inputs.py's (each edits a copy of the smoke project of tests/conftest.py, then runs
one stage script); the benchmark runs them, and more, on its own scratch project.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import bad_inputs as bi  # noqa: E402

CASES = [
    c for c in bi.CASES if c.rerun or c.label.startswith(("model file of another problem (register)", "--samples 5"))
]


@pytest.fixture(scope="module")
def base(project, tmp_path_factory):
    """The smoke project's files (every stage's outputs), without git, DVC's cache and the MLflow store."""
    dst = tmp_path_factory.mktemp("bad-inputs") / "base"
    shutil.copytree(project["dir"], dst, ignore=shutil.ignore_patterns(".git", ".dvc", "mlruns", "mlflow.db"))
    return dst


def test_the_cases_cover_every_kind_of_file_and_its_readers():
    def readers(rerun: str) -> set[str]:
        return {Path(c.cmd[0]).stem for c in CASES if c.rerun == rerun}

    assert {"zeroed", "renamed", "truncated"} <= {w for c in CASES for w in c.label.replace(")", "").split()}
    assert readers("generate@tabletop") == {"sample", "evaluate", "warmstart", "train", "gt_violation"}  # data
    assert readers("train@tabletop") == {"sample", "register"}  # the model files
    assert readers("gt_violation@tabletop") == {"train"}  # the curve
    assert readers("sample@tabletop-vanilla-0-val") == {"evaluate"}
    assert readers("sample@tabletop-vanilla-0-test") == {"warmstart"}  # the sample files
    assert {"--split", "test"} <= {a for c in CASES if c.rerun == "generate@tabletop" for a in c.cmd}


# The train stage reads its data and the curve once before any model starts (stages/train.py check_inputs), so a
# bad curve stops it before the vanilla model, which does not read the curve, could finish and write its files.
PARAMS = [pytest.param(c, id=c.label) for c in CASES]


@pytest.mark.slow
@pytest.mark.parametrize("case", PARAMS)
def test_a_bad_file_gives_one_line_and_loses_nothing(case, base, tmp_path):
    proj = tmp_path / "proj"
    shutil.copytree(base, proj)
    if case.edit:
        case.edit(proj)
    before = bi.snapshot(proj)
    rc, err, secs = bi.run(case.cmd, proj, bi.child_env(proj, {}), case.timeout)
    assert bi.judge(case, rc, err, secs, proj) == "CLEAR", err[-2000:]
    lines = [ln for ln in bi.message_lines(err) if not bi.OTHER_WARNING.match(ln) and "py.warnings" not in ln]
    assert len(lines) == 1, lines  # one line: the file, what is wrong with it, and `dvc repro <stage>`
    if case.rerun:
        assert f"dvc repro {case.rerun}" in lines[-1]
    assert bi.snapshot(proj) == before  # nothing written, nothing lost
