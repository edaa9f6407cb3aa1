"""A project moved or copied with its own MLflow store (mlflow.db, mlruns/) keeps working: its stages log there."""

from __future__ import annotations

import shutil

import pytest
from conftest import flush_journal


def _in_project(monkeypatch, root) -> None:
    """Work in the project at `root` as a stage does: its working directory, a dvc.yaml there (config.project_root)."""
    (root / "dvc.yaml").touch()
    monkeypatch.chdir(root)


def _log_one(tracking, root, text: str) -> str:
    """A stage run in the project at `root` (its own store: no MLFLOW_TRACKING_URI) that logs one artifact."""
    (root / "note.txt").write_text(text)
    with tracking.stage_run("generate", profile="smoke", params={"n": 1}, problem="tabletop") as run:
        run.log_artifact(root / "note.txt")
        return run.run_id


@pytest.mark.parametrize("how", ["moved", "copied"])
def test_a_moved_or_copied_project_keeps_its_store(tmp_path, monkeypatch, how):
    from mlflow.tracking import MlflowClient

    from trajdiff.infra import tracking

    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    monkeypatch.setenv("TRAJDIFF_PIPELINE_ID", "relocate-test")
    monkeypatch.setenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "false")
    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir()
    _in_project(monkeypatch, old)
    first = _log_one(tracking, old, "before")
    shutil.copytree(old, new)
    if how == "moved":
        shutil.rmtree(old)
    _in_project(monkeypatch, new)
    second = _log_one(tracking, new, "after")  # before the fix: SystemExit, "was the project copied or moved?"
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    assert exp.artifact_location == (new / "mlruns").as_uri()
    for run_id, text in ((first, "before"), (second, "after")):
        assert client.get_run(run_id).info.artifact_uri.startswith((new / "mlruns").as_uri() + "/")
        got = client.download_artifacts(run_id, "note.txt", str(tmp_path / run_id))
        assert open(got).read() == text  # the old run's artifact is found in the new place
    if how == "copied":  # the original project's store is its own still
        _in_project(monkeypatch, old)
        orig = MlflowClient(tracking_uri=tracking.tracking_uri()).get_experiment_by_name(tracking.EXPERIMENT)
        assert orig.artifact_location == (old / "mlruns").as_uri()
        assert not (old / "mlruns" / exp.experiment_id / second).exists()


def test_a_store_whose_artifacts_live_elsewhere_is_still_refused(tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    from trajdiff.infra import tracking

    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    _in_project(monkeypatch, tmp_path)
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    client.create_experiment(tracking.EXPERIMENT, artifact_location=(tmp_path.parent / "shared-artifacts").as_uri())
    with pytest.raises(SystemExit, match="outside this project"):
        _log_one(tracking, tmp_path, "x")


def test_a_store_kept_elsewhere_stops_the_stage_in_one_line_before_it_writes(tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    from trajdiff.infra import tracking
    from trajdiff.infra.runtime import run_stage

    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    _in_project(monkeypatch, tmp_path)
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    client.create_experiment(tracking.EXPERIMENT, artifact_location=(tmp_path.parent / "shared-artifacts").as_uri())
    out = tmp_path / "metrics.json"
    with pytest.raises(SystemExit) as exc:
        run_stage(lambda: out.write_text("{}"))  # the stage's main: never called
    message = str(exc.value)
    assert message.startswith("mlflow: experiment") and "outside this project" in message and "\n" not in message
    assert not out.exists()


@pytest.mark.slow
def test_a_copied_smoke_project_logs_into_its_own_store(project, tmp_path):
    """cp -a of a project with its own store, the original kept: a stage in the copy logs into the copy's store."""
    import sqlite3
    import subprocess

    env = {k: v for k, v in project["env"].items() if k != "MLFLOW_TRACKING_URI"}  # the project's own store
    orig, copy = tmp_path / "orig", tmp_path / "copy"
    shutil.copytree(project["dir"], orig, symlinks=True)
    stage = ["python", "stages/sample.py", "--problem", "tabletop", "--method", "uniform", "--split", "val"]
    subprocess.run(stage, cwd=orig, env=env, check=True, capture_output=True)  # the original's own store
    flush_journal(orig, env)  # its run replayed (the stages log deferred, as `make run` does)
    shutil.copytree(orig, copy, symlinks=True)
    done = subprocess.run(stage, cwd=copy, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    flush_journal(copy, env)

    def runs(root):
        with sqlite3.connect(root / "mlflow.db") as con:
            return dict(con.execute("SELECT run_uuid, artifact_uri FROM runs"))

    mine, theirs = runs(copy), runs(orig)
    new = set(mine) - set(theirs)
    assert new, "the copy's stage logged no run into the copy's store"
    assert all(mine[r].startswith((copy / "mlruns").resolve().as_uri()) for r in mine)  # every artifact is the copy's
    assert all(theirs[r].startswith((orig / "mlruns").resolve().as_uri()) for r in theirs)  # the original is kept
