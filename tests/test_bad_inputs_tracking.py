"""A project moved or copied with its own MLflow store (mlflow.db, mlruns/) keeps working: its stages log there."""

from __future__ import annotations

import shutil

import pytest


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
    monkeypatch.setattr(tracking, "PROJECT_ROOT", old)
    first = _log_one(tracking, old, "before")
    shutil.copytree(old, new)
    if how == "moved":
        shutil.rmtree(old)
    monkeypatch.setattr(tracking, "PROJECT_ROOT", new)
    second = _log_one(tracking, new, "after")  # before the fix: SystemExit, "was the project copied or moved?"
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    assert exp.artifact_location == (new / "mlruns").as_uri()
    for run_id, text in ((first, "before"), (second, "after")):
        assert client.get_run(run_id).info.artifact_uri.startswith((new / "mlruns").as_uri() + "/")
        got = client.download_artifacts(run_id, "note.txt", str(tmp_path / run_id))
        assert open(got).read() == text  # the old run's artifact is found in the new place
    if how == "copied":  # the original project's store is its own still
        monkeypatch.setattr(tracking, "PROJECT_ROOT", old)
        orig = MlflowClient(tracking_uri=tracking.tracking_uri()).get_experiment_by_name(tracking.EXPERIMENT)
        assert orig.artifact_location == (old / "mlruns").as_uri()
        assert not (old / "mlruns" / exp.experiment_id / second).exists()


def test_a_store_whose_artifacts_live_elsewhere_is_still_refused(tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    from trajdiff.infra import tracking

    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    monkeypatch.setattr(tracking, "PROJECT_ROOT", tmp_path)
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    client.create_experiment(tracking.EXPERIMENT, artifact_location=(tmp_path.parent / "shared-artifacts").as_uri())
    with pytest.raises(SystemExit, match="outside this project"):
        _log_one(tracking, tmp_path, "x")
