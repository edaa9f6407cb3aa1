"""End to end on a tiny profile in a fresh project copy: `dvc repro`, MLflow runs, a sweep, a DVC remote."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import yaml
from conftest import BIN, flush_journal
from conftest import run_cmd as _run

STAGES = (
    "generate@tabletop",
    "gt_violation@tabletop",
    "train@tabletop",
    "register@tabletop",
    "sample@tabletop-constrained-0-val",
    "sample@tabletop-constrained-0-test",
    "sample@tabletop-vanilla-0-val",
    "sample@tabletop-vanilla-0-test",
    "sample_uniform@tabletop-val",
    "sample_uniform@tabletop-test",
    "evaluate@tabletop-val",
    "evaluate@tabletop-test",
    "warmstart@tabletop",
    "time_to_solution@tabletop",
    "report",
)


@pytest.mark.slow
def test_dvc_repro_runs_every_stage(project):
    for stage in STAGES:
        assert f"Running stage '{stage}'" in project["log"]
    proj = project["dir"]
    summary = json.loads((proj / "reports/summary.json").read_text())
    every_arm = ("constrained", "vanilla", "uniform", "nearest")
    every_arm += tuple(f"{a}_proj" for a in every_arm)
    guided_arms = ("constrained_guided", "vanilla_guided", "constrained_guided_proj", "vanilla_guided_proj")
    for method in every_arm + guided_arms:
        t1 = summary["tabletop"][method]["table1"]
        assert t1["n"] == 3 * 2 and math.isfinite(t1["mean"])
        assert summary["val"]["tabletop"]["table1"][method]["pooled"]["n"] == 4 * 1  # val: its own count
    assert summary["val"]["tabletop"]["split"] == "val"
    refined = summary["tabletop"]["constrained_proj"]
    assert refined["table2"]["n"] > 0  # the sampling-time arms are warm-started too
    assert refined["table1"]["mean"] <= summary["tabletop"]["constrained"]["table1"]["mean"]  # projection lowers V
    assert set(summary["sampling"]["tabletop"]["claims"]) == set("efg")
    timing = summary["timing"]  # the stages' start-up and work before the report (tracking.pipeline_timing)
    assert timing["pipeline"] == "e2e-test" and timing["total_s"] >= timing["work_s"] > 0
    assert {"generate-tabletop", "train-tabletop-vanilla-0", "evaluate-tabletop-val"} <= set(timing["stages"])
    assert "## Where the time went" in (proj / "reports/report.md").read_text()
    guided = summary["tabletop"]["constrained_guided"]
    assert summary["sampling"]["tabletop"]["cost"]["constrained_guided"]
    table2 = pd.read_parquet(proj / "tables/test/tabletop/warmstart.parquet")
    assert set(table2.method) == set(every_arm)  # warmstart.arms: the guided arms are in Table 1 only
    assert guided["table2"] is None
    cost = json.loads((proj / "metrics/sample/test/tabletop/constrained_guided-0.json").read_text())
    assert cost["extra_time_per_sample_s"] is not None and cost["n"] == 3 * 2
    both = json.loads((proj / "metrics/sample/test/tabletop/constrained_guided_proj-0.json").read_text())
    assert both["extra_time_per_sample_s"] == cost["extra_time_per_sample_s"] + both["projection_time_per_sample_s"]
    md = (proj / "reports/report.md").read_text()
    assert "Claims" in md and "How the recipe was decided" in md
    again = _run([str(BIN / "dvc"), "repro"], proj, project["env"])
    assert "Running stage" not in again  # up to date: nothing recomputed


@pytest.mark.slow
def test_mlflow_holds_one_parent_and_a_run_per_stage(project):
    from mlflow.tracking import MlflowClient

    from trajdiff.infra.tracking import EXPERIMENT

    client = MlflowClient(tracking_uri=project["uri"])
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], filter_string="tags.pipeline_id = 'e2e-test'")
    parents = [r for r in runs if r.data.tags.get("kind") == "pipeline"]
    stages = [r for r in runs if r.data.tags.get("kind") == "stage"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert {r.data.tags["mlflow.parentRunId"] for r in stages} == {parents[0].info.run_id}
    assert {r.data.tags["stage"] for r in stages} == {
        "generate",
        "gt_violation",
        "train",
        "register",
        "sample",
        "project",
        "evaluate",
        "warmstart",
        "time_to_solution",
        "report",
    }
    assert all(r.info.status == "FINISHED" for r in stages)
    train = [r for r in stages if r.data.tags["stage"] == "train"]
    assert {r.data.tags["variant"] for r in train} == {"vanilla", "constrained"}
    assert all("final.l_diff" in r.data.metrics and "train.lr" in r.data.params for r in train)
    assert all(r.data.params["loss.lam"] == "0.1" for r in train if r.data.tags["variant"] == "constrained")
    arts = [a.path for a in client.list_artifacts(train[0].info.run_id, "model")]
    assert arts and arts[0].endswith(".pt")


def _leaves(d: dict, prefix: str = ""):
    for k, v in d.items():
        yield from (_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"])


@pytest.mark.slow
def test_sweep_with_dvc_exp_reruns_only_what_changed(project):
    proj, env = project["dir"], dict(project["env"])
    env.pop("TRAJDIFF_PIPELINE_ID")
    # a val-side sweep (the target evaluate@tabletop-val): only the stages the change reaches run, no test stage
    cmd = [str(BIN / "dvc"), "exp", "run", "-n", "lam1", "-S", "loss.constrained.lam=1.0", "evaluate@tabletop-val"]
    log = _run(cmd, proj, env)
    ran = {line.split("'")[1] for line in log.splitlines() if line.startswith("Running stage '")}
    assert ran == {"train@tabletop", "sample@tabletop-constrained-0-val", "evaluate@tabletop-val"}, ran
    # the vanilla model is written again from its finished checkpoint, bit for bit, so nothing downstream of it reruns
    assert "tabletop/vanilla-0: its finished checkpoint matches params, data and code: reused" in log
    assert "tabletop/constrained-0: its finished checkpoint" not in log
    assert "'sample@tabletop-vanilla-0-val' didn't change, skipping" in log
    flush_journal(proj, env)
    show = _run([str(BIN / "dvc"), "exp", "show", "--no-pager", "--csv"], proj, env)
    assert "lam1" in show
    metrics = json.loads(_run([str(BIN / "dvc"), "metrics", "show", "--json"], proj, env))[""]["data"]
    leaves = {f"{f}:{k}" for f, d in metrics.items() for k in _leaves(d["data"])}
    n_problems = len(yaml.safe_load((proj / "params.yaml").read_text())["problems"])
    assert 0 < len(leaves) < 60 * n_problems / 2  # `dvc exp show`'s metric columns: < 60 with the default's 2
    assert "metrics/headline/val/tabletop.json:delta.q25.lo" in leaves
    from mlflow.tracking import MlflowClient

    from trajdiff.infra.tracking import EXPERIMENT

    client = MlflowClient(tracking_uri=project["uri"])
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], filter_string="tags.dvc_exp = 'lam1'")
    assert any(r.data.tags.get("stage") == "train" and r.data.params.get("loss.lam") == "1.0" for r in runs)
    _run(["git", "checkout", "--", "."], proj, env)  # the project as committed again, for the tests after this one
    _run([str(BIN / "dvc"), "checkout", "--force"], proj, env)


@pytest.mark.slow
def test_outputs_round_trip_through_a_directory_remote(project, tmp_path):
    proj, env = project["dir"], project["env"]
    remote = tmp_path / "remote"
    _run([str(BIN / "dvc"), "remote", "add", "-d", "shared", str(remote)], proj, env)
    _run([str(BIN / "dvc"), "push"], proj, env)
    _run(["git", "commit", "-qam", "remote"], proj, env)
    clone = tmp_path / "clone"
    _run(["git", "clone", "-q", str(proj), str(clone)], tmp_path, env)
    assert not (clone / "models/tabletop/constrained-0.pt").exists()  # only its .gitignore is in git
    _run([str(BIN / "dvc"), "pull"], clone, env)
    assert (clone / "models/tabletop/constrained-0.pt").exists()
    assert (clone / "data/tabletop/solutions.parquet").read_bytes() == (
        proj / "data/tabletop/solutions.parquet"
    ).read_bytes()
    status = _run([str(BIN / "dvc"), "status"], clone, env)
    assert "up to date" in status, status
