"""MLflow tracking: the only module that imports mlflow. One parent run per pipeline, one child per stage."""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import subprocess
import time
from pathlib import Path
from typing import Iterator

from .config import PROJECT_ROOT

EXPERIMENT = os.environ.get("TRAJDIFF_MLFLOW_EXPERIMENT", "trajdiff")
_BATCH = 900  # MLflow accepts at most 1000 metrics per log_batch call


def tracking_uri(root: Path = PROJECT_ROOT) -> str:
    """MLFLOW_TRACKING_URI if set, else an absolute sqlite store at the project root."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path(root).resolve() / 'mlflow.db'}"


def git_commit(root: Path | None = None) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root or Path.cwd(), capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def pipeline_id() -> str:
    """TRAJDIFF_PIPELINE_ID if set (the Makefile sets one per `make run`), else the DVC experiment
    name (set by `dvc exp run`) or commit + hash of the working directory's params.yaml."""
    if os.environ.get("TRAJDIFF_PIPELINE_ID"):
        return os.environ["TRAJDIFF_PIPELINE_ID"]
    params = Path("params.yaml")
    digest = hashlib.sha1(params.read_bytes() if params.exists() else b"").hexdigest()[:10]
    prefix = os.environ.get("DVC_EXP_NAME") or git_commit(Path.cwd())[:10]
    return f"{prefix}-{digest}"


def flatten(d: dict, prefix: str = "") -> dict[str, object]:
    """{'a': {'b': 1}} -> {'a.b': 1}."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


class StageRun:
    """Handle on one stage's MLflow run: metrics, series, artifacts."""

    def __init__(self, client, run_id: str):
        self.client, self.run_id = client, run_id

    def log_metrics(self, metrics: dict, step: int | None = None) -> None:
        """Log every finite number of a (nested) metrics dict."""
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        items = [Metric(k, float(v), ts, step or 0) for k, v in flatten(metrics).items()
                 if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
        for i in range(0, len(items), _BATCH):
            self.client.log_batch(self.run_id, metrics=items[i: i + _BATCH])

    def log_series(self, rows: list[dict], step_key: str = "step") -> None:
        """Log a list of {'step': s, name: value, ...} rows as metric histories, in batches."""
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        items = [Metric(k, float(v), ts, int(r[step_key])) for r in rows for k, v in r.items()
                 if k != step_key and isinstance(v, (int, float)) and math.isfinite(v)]
        for i in range(0, len(items), _BATCH):
            self.client.log_batch(self.run_id, metrics=items[i: i + _BATCH])

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), artifact_path)
        elif path.exists():
            self.client.log_artifact(self.run_id, str(path), artifact_path)

    def set_tags(self, tags: dict) -> None:
        for k, v in tags.items():
            self.client.set_tag(self.run_id, k, str(v))


def _client():
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=tracking_uri())


def _experiment_id(client) -> str:
    exp = client.get_experiment_by_name(EXPERIMENT)
    if exp is not None:
        return exp.experiment_id
    try:
        return client.create_experiment(EXPERIMENT)
    except Exception:  # created concurrently by another stage
        return client.get_experiment_by_name(EXPERIMENT).experiment_id


def _parent_run(client, exp_id: str, pid: str, profile: str) -> str:
    found = client.search_runs([exp_id], filter_string=f"tags.pipeline_id = '{pid}' and tags.kind = 'pipeline'", max_results=1)
    if found:
        return found[0].info.run_id
    tags = {"pipeline_id": pid, "kind": "pipeline", "profile": profile, "git_commit": git_commit(),
            "mlflow.runName": f"pipeline {pid}"}
    if os.environ.get("DVC_EXP_NAME"):
        tags["dvc_exp"] = os.environ["DVC_EXP_NAME"]
    return client.create_run(exp_id, tags=tags).info.run_id


@contextlib.contextmanager
def stage_run(stage: str, *, profile: str, params: dict, problem: str = "", variant: str = "",
              seed: int | str = "", name: str | None = None) -> Iterator[StageRun]:
    """A child run for one stage execution under the pipeline's parent run.

    Tags: stage, problem, variant, seed, git commit, profile, pipeline id (and the DVC
    experiment name when DVC sets one). The run ends FAILED if the body raises.
    """
    client = _client()
    exp_id = _experiment_id(client)
    pid = pipeline_id()
    parent = _parent_run(client, exp_id, pid, profile)
    tags = {"mlflow.parentRunId": parent, "stage": stage, "problem": problem, "variant": variant,
            "seed": str(seed), "git_commit": git_commit(), "profile": profile, "pipeline_id": pid, "kind": "stage",
            "mlflow.runName": name or "-".join(str(s) for s in (stage, problem, variant, seed) if s != "")}
    if os.environ.get("DVC_EXP_NAME"):
        tags["dvc_exp"] = os.environ["DVC_EXP_NAME"]
    run_id = client.create_run(exp_id, tags=tags).info.run_id
    from mlflow.entities import Param

    flat = [Param(k, str(v)[:6000]) for k, v in flatten(params).items()]
    for i in range(0, len(flat), 90):
        client.log_batch(run_id, params=flat[i: i + 90])
    try:
        yield StageRun(client, run_id)
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        client.set_terminated(parent, "FAILED")
        raise
    client.set_terminated(run_id, "FINISHED")
    # The parent ends with its latest stage (and reopens in effect when the next one logs under it).
    client.set_terminated(parent, "FINISHED")


def download_model(uri: str, dst: Path) -> Path:
    """A model file from an MLflow artifact URI (runs:/<run_id>/model/<file>.pt) into dst."""
    import mlflow.artifacts

    return Path(mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(dst), tracking_uri=tracking_uri()))
