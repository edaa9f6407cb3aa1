"""Deferred MLflow logging (trajdiff.infra.journal): a stage's run recorded without MLflow, replayed by a flusher."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys

import pytest

from trajdiff.infra import journal, tracking


@pytest.fixture
def deferred(monkeypatch, tmp_path):
    """Deferred logging into a fresh store; the detached flusher is not started (each test flushes itself)."""
    monkeypatch.setenv("TRAJDIFF_MLFLOW_LOGGING", "deferred")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}")
    (tmp_path / "store").mkdir()
    spawned = []
    monkeypatch.setattr(journal, "spawn_flusher", spawned.append)
    monkeypatch.chdir(tmp_path)
    return {"pending": tmp_path / "store" / "mlflow.db.pending", "spawned": spawned, "dir": tmp_path}


def _client():
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=tracking.tracking_uri())


def _runs(**tags):
    client = _client()
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    query = " and ".join(f"tags.{k} = '{v}'" for k, v in tags.items())
    return client.search_runs([exp.experiment_id], filter_string=query)


def test_a_deferred_run_reaches_the_store_as_it_was_logged(deferred):
    data, plot = deferred["dir"] / "input.txt", deferred["dir"] / "curve.png"
    data.write_text("abc")
    plot.write_bytes(b"first")
    params = {"sampling": {"steps": 50}, "split": "val"}
    opened = tracking.stage_run("evaluate", profile="smoke", params=params, problem="tabletop", inputs=["input.txt"])
    with opened as run:
        assert isinstance(run, journal.JournalRun) and run.run_id is None
        run.log_metrics({"q25": 1.5, "bad": float("nan"), "nested": {"n": 3}})
        run.log_series([{"step": 1, "loss": 0.5}, {"step": 2, "loss": 0.25}])
        run.set_tags({"split": "val"})
        run.log_artifact(plot)
        (deferred["dir"] / "new.png").write_bytes(b"second")
        os.replace(deferred["dir"] / "new.png", plot)  # a rerun replaces the file: the logged one stays
    entries = sorted(deferred["pending"].glob("*.json"))
    assert len(entries) == 1 and deferred["spawned"] == [deferred["pending"]]
    entry = json.loads(entries[0].read_text())
    assert entry["status"] == "FINISHED" and entry["start_ms"] <= entry["end_ms"]

    assert tracking.flush_pending() == 1
    assert not list(deferred["pending"].glob("*.json")) and not (deferred["pending"] / entry["id"]).exists()
    (found,) = _runs(stage="evaluate", problem="tabletop")
    assert found.data.tags["split"] == "val" and found.data.tags["journal_id"] == entry["id"]
    assert found.data.params == {"sampling.steps": "50", "split": "val"}
    metrics = found.data.metrics
    assert metrics["q25"] == 1.5 and metrics["nested.n"] == 3 and "bad" not in metrics
    assert metrics["loss"] == 0.25 and {"stage_startup_s", "stage_work_s"} <= set(metrics)
    history = _client().get_metric_history(found.info.run_id, "loss")
    assert [(m.step, m.value) for m in history] == [(1, 0.5), (2, 0.25)]
    assert (found.info.start_time, found.info.end_time) == (entry["start_ms"], entry["end_ms"])
    assert found.info.status == "FINISHED"
    local = _client().download_artifacts(found.info.run_id, "curve.png", str(deferred["dir"] / "dl"))
    assert open(local, "rb").read() == b"first"
    assert [d.dataset.name for d in found.inputs.dataset_inputs] == ["input.txt"]
    (parent,) = _runs(kind="pipeline")
    assert found.data.tags["mlflow.parentRunId"] == parent.info.run_id


def test_a_body_that_raises_is_replayed_failed(deferred):
    with pytest.raises(SystemExit), tracking.stage_run("sample", profile="smoke", params={}, problem="twocar"):
        raise SystemExit("data/twocar/problems.parquet: bad file")
    assert tracking.flush_pending() == 1
    (found,) = _runs(stage="sample", problem="twocar")
    assert found.info.status == "FAILED"


def test_a_failed_replay_keeps_the_entry_for_the_next_flush(deferred, monkeypatch):
    with tracking.stage_run("report", profile="smoke", params={}):
        pass
    real = tracking.replay
    monkeypatch.setattr(tracking, "replay", lambda entry, files: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(RuntimeError, match=r"\.json: not replayed into MLflow \(OSError: disk full\)"):
        tracking.flush_pending()
    assert len(list(deferred["pending"].glob("*.json"))) == 1  # nothing lost
    monkeypatch.setattr(tracking, "replay", real)
    assert tracking.flush_pending() == 1 and len(_runs(stage="report")) == 1


def test_an_entry_replayed_twice_leaves_one_run(deferred):
    with tracking.stage_run("report", profile="smoke", params={}):
        pass
    (path,) = deferred["pending"].glob("*.json")
    entry = json.loads(path.read_text())
    first = tracking.replay(entry, deferred["pending"] / path.stem)  # a flusher killed before it removed the entry
    second = tracking.replay(entry, deferred["pending"] / path.stem)
    assert first != second and [r.info.run_id for r in _runs(stage="report")] == [second]


def test_one_flusher_at_a_time(deferred):
    with tracking.stage_run("report", profile="smoke", params={}):
        pass
    with open(deferred["pending"] / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another flusher is replaying
        assert journal.flush(deferred["pending"], tracking.replay, wait=False) == 0
        with pytest.raises(TimeoutError, match="another flusher held the lock"):
            journal.flush(deferred["pending"], tracking.replay, timeout_s=0.3)
    assert journal.flush(deferred["pending"], tracking.replay) == 1


def test_a_stage_process_logs_without_importing_mlflow_and_its_flusher_replays_it(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = dict(os.environ, MLFLOW_TRACKING_URI=uri, TRAJDIFF_MLFLOW_LOGGING="deferred", TRAJDIFF_PIPELINE_ID="p1")
    code = (
        "import sys\n"
        "from trajdiff.infra.tracking import stage_run\n"
        "with stage_run('report', profile='smoke', params={'a': 1}) as run:\n"
        "    run.log_metrics({'x': 2.0})\n"
        "print('mlflow' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"  # MLflow's import and store set-up are off the stage's path
    assert tracking.flush_pending(pending=journal.pending_dir(uri)) >= 0  # waits for the detached flusher
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    (found,) = client.search_runs([exp.experiment_id], filter_string="tags.stage = 'report'")
    assert found.data.metrics["x"] == 2.0 and found.data.tags["pipeline_id"] == "p1"
    assert not list(journal.pending_dir(uri).glob("*.json"))


def test_a_bad_logging_mode_is_named(monkeypatch):
    monkeypatch.setenv("TRAJDIFF_MLFLOW_LOGGING", "later")
    with pytest.raises(SystemExit, match="TRAJDIFF_MLFLOW_LOGGING must be one of .'deferred', 'direct'., got 'later'"):
        journal.logging_mode("sqlite:////tmp/mlflow.db")


def test_only_a_sqlite_store_is_logged_deferred(monkeypatch):
    monkeypatch.setenv("TRAJDIFF_MLFLOW_LOGGING", "deferred")
    assert journal.logging_mode("sqlite:////tmp/mlflow.db") == "deferred"
    assert journal.logging_mode("http://127.0.0.1:5000") == "direct"
    pending = journal.pending_dir("sqlite:////tmp/x/mlflow.db")
    assert pending == journal.Path("/tmp/x/mlflow.db.pending")
    assert journal.store_uri(pending) == "sqlite:////tmp/x/mlflow.db"
    assert journal.pending_dir("sqlite:///rel/mlflow.db") == journal.Path("rel/mlflow.db.pending")
