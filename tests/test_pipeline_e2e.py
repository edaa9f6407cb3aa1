"""End to end: `dvc repro` of the real pipeline on a tiny profile in a fresh project copy."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from trajdiff.config import render_profile

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _tiny_params() -> dict:
    raw = render_profile("smoke")
    raw["problems"] = ["tabletop"]
    raw["seeds"] = [0]
    raw["generate"]["tabletop"].update(n_train=8, n_val=2, n_test=3, starts=2, test_starts=2)
    raw["sample"]["tabletop"].update(n_problems=3, n_samples=2)
    raw["warmstart"]["tabletop"].update(n_problems=2, n_samples=2)
    return raw


def _run(cmd, cwd, env):
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, f"{cmd} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout + out.stderr


@pytest.mark.slow
def test_dvc_repro_runs_every_stage_and_logs_to_mlflow(tmp_path):
    proj = tmp_path / "proj"
    proj.mkdir()
    for item in ("dvc.yaml", "stages", "src", "profiles"):
        src = ROOT / item
        (shutil.copytree if src.is_dir() else shutil.copy)(src, proj / item)
    (proj / "params.yaml").write_text(yaml.safe_dump(_tiny_params(), sort_keys=False))
    env = dict(os.environ, PATH=f"{BIN}:{os.environ['PATH']}", TRAJDIFF_PIPELINE_ID="e2e-test", OMP_NUM_THREADS="1")
    _run(["git", "init", "-q"], proj, env)
    _run([str(BIN / "dvc"), "init", "-q"], proj, env)
    log = _run([str(BIN / "dvc"), "repro"], proj, env)
    for stage in ("generate@tabletop", "gt_violation@tabletop", "train@tabletop-vanilla-0",
                  "train@tabletop-constrained-0", "sample@tabletop-constrained-0", "sample_uniform@tabletop",
                  "evaluate@tabletop", "warmstart@tabletop", "report"):
        assert f"Running stage '{stage}'" in log

    summary = json.loads((proj / "reports/summary.json").read_text())
    for method in ("constrained", "vanilla", "uniform"):
        t1 = summary["tabletop"][method]["table1"]
        assert t1["n"] == 3 * 2 and math.isfinite(t1["mean"])
    assert "Claims" in (proj / "reports/report.md").read_text()

    # A second repro finds everything up to date (the outputs are reproducible from the lock).
    again = _run([str(BIN / "dvc"), "repro"], proj, env)
    assert "Running stage" not in again

    from mlflow.tracking import MlflowClient

    from trajdiff.tracking import EXPERIMENT, tracking_uri
    client = MlflowClient(tracking_uri=tracking_uri())
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], filter_string="tags.pipeline_id = 'e2e-test'")
    parents = [r for r in runs if r.data.tags.get("kind") == "pipeline"]
    stages = [r for r in runs if r.data.tags.get("kind") == "stage"]
    assert len(parents) == 1
    assert {r.data.tags["mlflow.parentRunId"] for r in stages} == {parents[0].info.run_id}
    assert {r.data.tags["stage"] for r in stages} == {"generate", "gt_violation", "train", "sample", "evaluate",
                                                     "warmstart", "report"}
    assert all(r.info.status == "FINISHED" for r in stages)
    train = [r for r in stages if r.data.tags["stage"] == "train"]
    assert {r.data.tags["variant"] for r in train} == {"vanilla", "constrained"}
    assert all("final.l_diff" in r.data.metrics for r in train)
