"""MLflow as a dependency: an unreachable store fails fast, killed stages' runs end FAILED, artifacts stay home."""

import logging
import shutil
import subprocess
import time
import warnings

import pytest
from mlflow.tracking import MlflowClient

from trajdiff.infra import tracking
from trajdiff.infra.tracking import EXPERIMENT, HTTP_DEFAULTS, TrackingError, stage_run


def test_unreachable_server_fails_within_30_s_naming_the_uri(monkeypatch):
    for key in HTTP_DEFAULTS:
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")  # discard port: nothing listens
    t0 = time.monotonic()
    with pytest.raises(SystemExit) as err:
        with stage_run("train", profile="smoke", params={}):
            pass
    assert time.monotonic() - t0 < 30
    assert "http://127.0.0.1:9 is unreachable" in str(err.value) and "MLFLOW_TRACKING_URI" in str(err.value)


def test_a_model_uri_that_does_not_exist_is_named(tmp_path):
    with pytest.raises(TrackingError, match="cannot download runs:/0123456789abcdef/model/x.pt from .*not found"):
        tracking.download_model("runs:/0123456789abcdef/model/x.pt", tmp_path)


def test_run_left_running_by_a_killed_stage_is_marked_failed():
    dead = subprocess.Popen(["true"])
    dead.wait()
    with stage_run("sample", profile="smoke", params={}, problem="tabletop", variant="vanilla", seed=0) as first:
        pass
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    client.update_run(first.run_id, status="RUNNING")  # as a SIGKILL leaves it ...
    client.set_tag(first.run_id, "pid", str(dead.pid))  # ... from a process that is gone
    other = client.create_run(
        client.get_experiment_by_name(EXPERIMENT).experiment_id,
        tags={
            "stage": "sample",
            "problem": "tabletop",
            "variant": "vanilla",
            "seed": "0",
            "host": "elsewhere",
            "pid": str(dead.pid),
        },
    ).info.run_id
    with stage_run("sample", profile="smoke", params={}, problem="tabletop", variant="vanilla", seed=0) as second:
        pass
    assert client.get_run(first.run_id).info.status == "FAILED"
    assert client.get_run(first.run_id).data.tags["stale_marked_by"] == second.run_id
    assert client.get_run(other).info.status == "RUNNING"  # another host's run is left alone
    tags = client.get_run(second.run_id).data.tags
    assert tags["mlflow.source.git.commit"] == tags["git_commit"] and tags["git_dirty"] in ("true", "false", "unknown")


def test_artifacts_of_the_projects_own_store_stay_in_the_project(tmp_path, monkeypatch):
    project = tmp_path / "copy"
    project.mkdir()
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    (project / "dvc.yaml").touch()
    monkeypatch.chdir(project)  # the project a stage works in: its working directory (config.project_root)
    with stage_run("report", profile="smoke", params={}) as run:
        pass
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    assert client.get_run(run.run_id).info.artifact_uri.startswith((project.resolve() / "mlruns").as_uri())
    shutil.copytree(project, tmp_path / "new")  # a copied project, its store included: it points to its own mlruns
    monkeypatch.chdir(tmp_path / "new")
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    tracking._experiment_id(client)
    new_root = ((tmp_path / "new").resolve() / "mlruns").as_uri()
    assert client.get_run(run.run_id).info.artifact_uri.startswith(new_root)  # (tests/test_bad_inputs_tracking.py)


@pytest.mark.slow
def test_registry_round_trip_gives_the_samples_of_the_pt_file(project, tmp_path):
    import mlflow.pyfunc
    import numpy as np
    import pandas as pd
    import torch

    from trajdiff.infra.config import SamplingParams
    from trajdiff.infra.tracking import download_registered_weights, register_model
    from trajdiff.modeling.models import load_trained
    from trajdiff.modeling.sampler import model_samples
    from trajdiff.problems import get_problem

    model_file = project["dir"] / "models/tabletop/constrained-0.pt"
    problem = get_problem("tabletop")
    _, p = problem.sample_instances(2, 1_000_000)
    logged = []  # MLflow's own log lines (its loggers do not propagate)
    handler = logging.Handler()
    handler.emit = lambda record: logged.append(record.getMessage())
    logging.getLogger("mlflow").addHandler(handler)
    try:
        with stage_run("register", profile="smoke", params={}) as run, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            info = register_model(
                run, model_file, name="t-tabletop-constrained", alias="seed-0", example_p=p, tags={"seed": 0}
            )
    finally:
        logging.getLogger("mlflow").removeHandler(handler)
    assert not [w for w in caught if "integer column" in str(w.message)]  # the signature is declared, not inferred
    assert not [m for m in logged if "CloudPickle" in m]  # models from code: nothing pickled (a handler here sees it)
    assert info["model_uri"] == "models:/t-tabletop-constrained@seed-0" and info["version"] == 1
    loaded = mlflow.pyfunc.load_model(info["model_uri"])
    got = loaded.predict(
        pd.DataFrame(p, columns=[f"p{i}" for i in range(p.shape[1])]),
        params={"n_samples": 3, "seed": 5, "guidance": 4.0},
    )
    assert got.row.tolist() == [0, 0, 0, 1, 1, 1] and got.sample_idx.tolist() == [0, 1, 2] * 2
    model, schedule, norm, config = load_trained(model_file, problem, use_ema=True)
    cfg = SamplingParams(
        guidance={"tabletop": 4.0},
        rescale=0.0,
        sampler="ddpm",
        ddim_steps=50,
        use_ema=True,
        batch_size=6,
        seed=5,
        precision="fp32",
    )
    want, _ = model_samples(
        problem,
        model,
        schedule,
        norm,
        p,
        n_samples=3,
        prediction=config["model"]["prediction"],
        cfg=cfg,
        generator=torch.Generator().manual_seed(5),
        progress=False,
    )
    np.testing.assert_array_equal(got[[f"x{i}" for i in range(problem.x_dim)]].to_numpy(), want)
    weights = download_registered_weights(info["model_uri"], tmp_path)  # what `trajdiff solve` loads
    assert weights.read_bytes() == model_file.read_bytes()


def _dataset_inputs(run_id):
    run = MlflowClient(tracking_uri=tracking.tracking_uri()).get_run(run_id)
    return {
        d.dataset.name: (d.dataset.digest, {t.key: t.value for t in d.tags}, d.dataset.source_type)
        for d in run.inputs.dataset_inputs
    }


def test_a_stage_run_records_its_inputs_with_dvc_or_sha256_digests(tmp_path, monkeypatch):
    import hashlib
    import os

    import yaml

    monkeypatch.chdir(tmp_path)
    (tmp_path / "data/tabletop").mkdir(parents=True)
    (tmp_path / "data/tabletop/solutions.parquet").write_bytes(b"12345")
    (tmp_path / "data/tabletop/normalisation.json").write_text("{}")
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt/curve.parquet").write_bytes(b"curve")
    lock = {
        "schema": "2.0",
        "stages": {
            "generate@tabletop": {
                "outs": [{"path": "data/tabletop", "md5": "d" * 32 + ".dir", "size": 7, "nfiles": 2}]
            },
            "train@x": {"deps": [{"path": "gt/curve.parquet", "md5": "e" * 32, "size": 5}]},  # a dep: not trusted
        },
    }
    (tmp_path / "dvc.lock").write_text(yaml.safe_dump(lock))
    inputs = ["data/tabletop", "gt/curve.parquet", "not/there.parquet"]
    with stage_run("train", profile="smoke", params={}, problem="tabletop", inputs=inputs) as run:
        pass
    got = _dataset_inputs(run.run_id)
    assert set(got) == {"data/tabletop", "gt/curve.parquet"}  # a missing path is skipped
    digest, tags, source_type = got["data/tabletop"]
    assert digest == "d" * 32 + ".dir" and tags["digest_kind"] == "dvc-md5" and tags["mlflow.data.context"] == "train"
    assert source_type == "local"
    digest, tags, _ = got["gt/curve.parquet"]
    full = hashlib.sha256(b"curve").hexdigest()
    assert tags["digest_kind"] == "sha256" and tags["digest_sha256"] == full and digest == full[:32]

    later = (tmp_path / "dvc.lock").stat().st_mtime + 5  # data changed after dvc.lock was written
    os.utime(tmp_path / "data/tabletop/solutions.parquet", (later, later))
    with stage_run("train", profile="smoke", params={}, problem="tabletop", inputs=inputs[:1]) as run:
        pass
    digest, tags, _ = _dataset_inputs(run.run_id)["data/tabletop"]
    assert tags["digest_kind"] == "sha256" and digest != "d" * 32 + ".dir"


def test_system_metrics_are_sampled_and_never_block_or_fail_a_stage(monkeypatch):
    import sys

    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "0.2")
    t0 = time.monotonic()
    with stage_run("report", profile="smoke", params={}) as run:
        time.sleep(1.0)
    assert time.monotonic() - t0 < 15
    metrics = MlflowClient(tracking_uri=tracking.tracking_uri()).get_run(run.run_id).data.metrics
    assert any(k.startswith("system/cpu_utilization") for k in metrics), sorted(metrics)

    monkeypatch.setitem(sys.modules, "psutil", None)  # psutil not installed: no sampler, the stage runs
    with stage_run("report", profile="smoke", params={}) as run:
        pass
    client = MlflowClient(tracking_uri=tracking.tracking_uri())
    assert client.get_run(run.run_id).info.status == "FINISHED"
    assert not [k for k in client.get_run(run.run_id).data.metrics if k.startswith("system/")]


def test_pipeline_timing_gathers_each_finished_stage_runs_start_up_and_work(monkeypatch):
    from trajdiff.infra import runinfo

    monkeypatch.setenv("TRAJDIFF_PIPELINE_ID", "timing-test")
    monkeypatch.setattr(tracking, "_LAST_END", [])  # a fresh stage process: no run closed before, no main marked
    monkeypatch.setattr(runinfo, "_MAIN", [])
    with stage_run("generate", profile="smoke", params={}, problem="tabletop"):
        time.sleep(0.2)
    with stage_run("evaluate", profile="smoke", params={}, problem="tabletop") as run:
        run.set_tags({"split": "val"})
    with pytest.raises(RuntimeError), stage_run("train", profile="smoke", params={}, problem="tabletop"):
        raise RuntimeError("a failed stage has no times")
    timing = tracking.pipeline_timing()
    assert timing["pipeline"] == "timing-test"
    assert set(timing["stages"]) == {"generate-tabletop", "evaluate-tabletop-val"}
    gen, ev = timing["stages"]["generate-tabletop"], timing["stages"]["evaluate-tabletop-val"]
    assert 0.2 <= gen["work_s"] < 5 and gen["startup_s"] > 0
    assert ev["work_s"] < 0.2 <= gen["work_s"]  # a later run's work counts from the run before it closed
    assert timing["work_s"] == pytest.approx(sum(s["work_s"] for s in timing["stages"].values()))
    assert timing["total_s"] >= gen["work_s"]
    assert tracking.pipeline_timing("another-pipeline")["stages"] == {}


def test_the_report_says_where_the_time_went_per_stage_kind():
    from trajdiff.report.timing import timing_section

    timing = {
        "pipeline": "p",
        "total_s": 600.0,
        "startup_s": 90.0,
        "work_s": 480.0,
        "stages": {
            "sample-tabletop-vanilla-0-val": {"startup_s": 30.0, "work_s": 60.0},
            "sample-tabletop-vanilla-0-test": {"startup_s": 30.0, "work_s": 120.0},
            "train-tabletop": {"startup_s": 30.0, "work_s": 300.0},
        },
    }
    lines = timing_section(timing, {"machine.cpu": "CPU", "machine.isa": "AVX2", "machine.cores": "2"})
    assert "on CPU (AVX2, 2 cores): 10.0 min" in lines[3] and "start-up (process start" in lines[3]
    assert lines[-2:] == ["| sample | 2 | 1.0 | 3.0 |", "| train | 1 | 0.5 | 5.0 |"]
    assert timing_section({"stages": {}}, {}) == []
