"""MLflow tracking: the only module that imports mlflow. One parent run per pipeline, one child per stage.

A stage's run is logged live (TRAJDIFF_MLFLOW_LOGGING=direct, a remote store, the register stage) or, with a local
sqlite store, recorded without MLflow and replayed by a flusher (trajdiff.infra.journal, `replay` here)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import socket
import threading
import time
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

from trajdiff.infra.config import project_root
from trajdiff.infra.journal import (
    JournalRun,
    finite_metrics,
    flush,
    input_records,
    logging_mode,
    pending_dir,
    series_metrics,
)
from trajdiff.infra.machine import machine_tags
from trajdiff.infra.runinfo import flatten, git_commit, git_dirty, main_mark, pipeline_id, process_age_s
from trajdiff.infra.store import EXPERIMENT, artifact_root, local_path, outside_message, relocate_store, tracking_uri

logger = logging.getLogger(__name__)

_LAST_END: list[float] = []  # perf_counter when this process's previous stage run closed: the next one's work starts
_BATCH = 900  # MLflow accepts at most 1000 metrics per log_batch call


# An unreachable tracking server must fail a stage in seconds, not after MLflow's default ~4 minutes of
# retries: few retries, short back-off and timeout (the user's own settings win).
HTTP_DEFAULTS = {
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
    "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER": "0",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "6",
}


class TrackingError(RuntimeError):
    """The MLflow store cannot be used; the message names the URI and what to do."""


class StageRun:
    """Handle on one stage's MLflow run: metrics, series, artifacts."""

    def __init__(self, client, run_id: str):
        self.client, self.run_id = client, run_id

    def log_metrics(self, metrics: dict, step: int | None = None) -> None:
        """Log every finite number of a (nested) metrics dict."""
        _log_metric_items(self.client, self.run_id, finite_metrics(metrics, int(time.time() * 1000), step or 0))

    def log_series(self, rows: list[dict], step_key: str = "step") -> None:
        """Log a list of {'step': s, name: value, ...} rows as metric histories, in batches."""
        _log_metric_items(self.client, self.run_id, series_metrics(rows, int(time.time() * 1000), step_key))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), artifact_path)
        elif path.exists():
            self.client.log_artifact(self.run_id, str(path), artifact_path)

    def set_tags(self, tags: dict) -> None:
        for k, v in tags.items():
            self.client.set_tag(self.run_id, k, str(v))

    def log_inputs(self, paths: Iterable, *, context: str) -> list[dict]:
        """Record input files or directories as MLflow dataset inputs (metadata only: path and digest).

        The digest is the DVC md5 of the path from dvc.lock when current, else its sha256 (first 32 hex
        characters; MLflow allows 36, the full hash is the input tag `sha256`). Missing paths are skipped.
        Args:
            paths: paths relative to the project root.  context: the mlflow.data.context tag (the stage).
        Returns:
            digests.input_digest() of each path logged, with its resolved path ("source").
        """
        found = input_records(paths)
        _log_dataset_inputs(self.client, self.run_id, found, context)
        return found


def _log_metric_items(client, run_id: str, items: list[list]) -> None:
    """[[key, value, timestamp ms, step], ...] (journal.finite_metrics) in batches."""
    from mlflow.entities import Metric

    metrics = [Metric(k, v, ts, step) for k, v, ts, step in items]
    for i in range(0, len(metrics), _BATCH):
        client.log_batch(run_id, metrics=metrics[i : i + _BATCH])


def _log_dataset_inputs(client, run_id: str, records: list[dict], context: str) -> None:
    """journal.input_records' digests as MLflow dataset inputs (metadata only: path and digest)."""
    from mlflow.data.dataset_source_registry import resolve_dataset_source
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.entities import DatasetInput, InputTag
    from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

    inputs = []
    for d in records:
        with warnings.catch_warnings():  # local paths match two equivalent source kinds: MLflow warns
            warnings.simplefilter("ignore")
            source = resolve_dataset_source(d["source"])
        dataset = MetaDataset(source, name=d["path"], digest=d["digest"])._to_mlflow_entity()
        extra = {k: str(d[k]) for k in ("kind", "sha256", "size", "nfiles") if k in d}
        tags = [InputTag(MLFLOW_DATASET_CONTEXT, context)] + [InputTag(f"digest_{k}", v) for k, v in extra.items()]
        inputs.append(DatasetInput(dataset, tags=tags))
    if inputs:
        client.log_inputs(run_id, datasets=inputs)


def _client(uri: str | None = None):
    for key, value in HTTP_DEFAULTS.items():
        os.environ.setdefault(key, value)
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri or tracking_uri())


def _experiment_id(client) -> str:
    uri = tracking_uri()
    try:
        exp = client.get_experiment_by_name(EXPERIMENT)
    except Exception as err:
        raise TrackingError(
            f"MLflow tracking store {uri} is unreachable ({type(err).__name__}); check "
            f"MLFLOW_TRACKING_URI (unset it to use the project's sqlite store)"
        ) from None
    own_store = not os.environ.get("MLFLOW_TRACKING_URI")
    if exp is None:
        try:
            return client.create_experiment(EXPERIMENT, artifact_location=artifact_root() if own_store else None)
        except Exception:  # created concurrently by another stage
            return client.get_experiment_by_name(EXPERIMENT).experiment_id
    where = local_path(exp.artifact_location)
    if own_store and where is not None and not where.resolve().is_relative_to(project_root()):
        if where.name == "mlruns" and relocate_store(where):  # the project's own store, moved or copied with it
            return client.get_experiment_by_name(EXPERIMENT).experiment_id
        raise TrackingError(outside_message(uri, exp.artifact_location))
    return exp.experiment_id


def _start_system_metrics(run_id: str):
    """MLflow's system-metrics sampler on the run (what start_run(log_system_metrics=True) starts), or None.

    Off without psutil, with MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING=false, or on any error: it never fails a stage.
    """
    if os.environ.get("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "").strip().lower() in ("false", "0", "no"):
        return None
    try:
        import psutil  # noqa: F401  (MLflow's sampler needs it)
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)  # no start/stop chatter per stage
        monitor = SystemMetricsMonitor(run_id, tracking_uri=tracking_uri())
        monitor.start()
        return monitor
    except Exception as err:
        logger.debug("system metrics logging off: %s", err)
        return None


def _stop_system_metrics(monitor, timeout_s: float = 10.0) -> None:
    """Stop the sampler and flush its metrics, waiting at most timeout_s (a stuck store cannot hang a stage)."""
    if monitor is None:
        return

    def finish():
        try:
            monitor.finish()
        except Exception as err:
            logger.debug("system metrics: %s", err)

    stopper = threading.Thread(target=finish, daemon=True, name="stop-system-metrics")
    stopper.start()
    stopper.join(timeout_s)
    if stopper.is_alive():
        logger.warning("system metrics: the sampler did not stop within %.0f s; left behind", timeout_s)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def fail_stale_runs(client, exp_id: str, tags: dict, new_run: str) -> list[str]:
    """Mark FAILED the RUNNING runs of the same stage (stage, problem, variant, seed) whose process is gone.

    A SIGKILLed stage cannot end its run; the next execution of that stage finds it. Only runs started on
    this host by a process that no longer exists are touched, so a concurrent run elsewhere is left alone.
    Returns:
        the run ids marked FAILED.
    """
    keys = ("stage", "problem", "variant", "seed")
    filt = " and ".join([f"tags.{k} = '{tags[k]}'" for k in keys] + ["attributes.status = 'RUNNING'"])
    stale = []
    for r in client.search_runs([exp_id], filter_string=filt, max_results=100):
        t = r.data.tags
        if r.info.run_id == new_run or t.get("host") != socket.gethostname() or not t.get("pid", "").isdigit():
            continue
        if not _pid_alive(int(t["pid"])):
            client.set_tag(r.info.run_id, "stale_marked_by", new_run)
            client.set_terminated(r.info.run_id, "FAILED")
            stale.append(r.info.run_id)
    return stale


def _parent_run(client, exp_id: str, stage_tags: dict) -> str:
    """The pipeline's parent run (found by its pipeline_id, else created from a stage run's tags)."""
    pid, profile, commit = stage_tags["pipeline_id"], stage_tags["profile"], stage_tags["git_commit"]
    found = client.search_runs(
        [exp_id], filter_string=f"tags.pipeline_id = '{pid}' and tags.kind = 'pipeline'", max_results=1
    )
    if found:
        return found[0].info.run_id
    tags = {
        "pipeline_id": pid,
        "kind": "pipeline",
        "profile": profile,
        "git_commit": commit,
        "mlflow.source.git.commit": commit,
        "mlflow.runName": f"pipeline {pid}",
    }
    if stage_tags.get("dvc_exp"):
        tags["dvc_exp"] = stage_tags["dvc_exp"]
    return client.create_run(exp_id, tags=tags).info.run_id


def _stage_tags(stage: str, *, problem: str, variant: str, seed, profile: str, pipeline: str) -> dict[str, str]:
    """A stage run's own tags: what ran, from which commit, where (host, pid, the machine), in which pipeline."""
    commit = git_commit()
    tags = {
        "stage": stage,
        "problem": problem,
        "variant": variant,
        "seed": str(seed),
        "git_commit": commit,
        "mlflow.source.git.commit": commit,
        "git_dirty": git_dirty(),
        "profile": profile,
        "pipeline_id": pipeline,
        "kind": "stage",
        "host": socket.gethostname(),
        "pid": str(os.getpid()),
        **machine_tags(),  # CPU model, ISA level, torch / MKL / oneDNN versions: timings and low bits depend on them
    }
    if os.environ.get("DVC_EXP_NAME"):
        tags["dvc_exp"] = os.environ["DVC_EXP_NAME"]
    return tags


def _log_params(client, run_id: str, params: dict) -> None:
    """The stage's params, flattened (a.b.c), in batches of 90 (values cut at MLflow's 6,000 characters)."""
    from mlflow.entities import Param

    flat = [Param(k, str(v)[:6000]) for k, v in flatten(params).items()]
    for i in range(0, len(flat), 90):
        client.log_batch(run_id, params=flat[i : i + 90])


@contextlib.contextmanager
def stage_run(
    stage: str,
    *,
    profile: str,
    params: dict,
    problem: str = "",
    variant: str = "",
    seed: int | str = "",
    name: str | None = None,
    inputs: Iterable = (),
    live: bool = False,
) -> Iterator[StageRun | JournalRun]:
    """A child run for one stage execution under the pipeline's parent run.

    Tags: stage, problem, variant, seed, git commit (also as mlflow.source.git.commit) and dirty flag, profile,
    pipeline id, host and pid, the machine (machine.machine_tags) and the DVC experiment name when DVC sets one.
    The run ends FAILED if the body raises. `inputs` (the stage's data deps, paths relative to the project root)
    are logged as dataset inputs (StageRun.log_inputs). With a local sqlite store the run is a journal.JournalRun,
    replayed into the store after the stage (no MLflow import in the stage); it is opened in the store at once
    (a StageRun) with `live` (the register stage logs a model into it), TRAJDIFF_MLFLOW_LOGGING=direct or any other
    store: then earlier runs of the same stage left RUNNING by a killed process are marked FAILED, and system
    metrics (system/...) are sampled while it is open when psutil is installed.
    Raises:
        TrackingError: the store is unreachable, or its experiment keeps artifacts outside this project.
    """
    t_enter = time.perf_counter()
    pid, uri = pipeline_id(), tracking_uri()
    run_name = name or "-".join(str(s) for s in (stage, problem, variant, seed) if s != "")
    tags = _stage_tags(stage, problem=problem, variant=variant, seed=seed, profile=profile, pipeline=pid)
    tags["mlflow.runName"] = run_name
    opened = _live_run if live or logging_mode(uri) == "direct" else _journal_run
    with opened(tags, flatten(params)) as run:
        run.log_inputs(inputs, context=stage)
        # the process's first run: from process start (imports, params, MLflow); a later one: its own set-up
        setup_s = time.perf_counter() - t_enter
        startup_s, origin = _timeline(t_enter, setup_s)
        logger.info("%s: start-up %.1f s (imports, params, MLflow run), work begins", run_name, startup_s)
        yield run
        t_end = time.perf_counter()
        work_s = max(0.0, t_end - origin - setup_s)
        _LAST_END[:] = [t_end]
        run.log_metrics({"stage_startup_s": startup_s, "stage_work_s": work_s})
        logger.info("%s: done: start-up %.1f s, work %.1f s", run_name, startup_s, work_s)


@contextlib.contextmanager
def _live_run(tags: dict, params: dict) -> Iterator[StageRun]:
    """The run opened in the store now, under the pipeline's parent; FINISHED or FAILED as the body ends."""
    client = _client()  # the first MLflow import of the process
    try:
        exp_id = _experiment_id(client)
    except TrackingError as err:
        raise SystemExit(f"mlflow: {err}") from None
    parent = _parent_run(client, exp_id, tags)
    tags = {**tags, "mlflow.parentRunId": parent}
    run_id = client.create_run(exp_id, tags=tags).info.run_id
    fail_stale_runs(client, exp_id, tags, run_id)
    _log_params(client, run_id, params)
    run, monitor = StageRun(client, run_id), _start_system_metrics(run_id)
    try:
        try:
            yield run
        finally:
            _stop_system_metrics(monitor)
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        client.set_terminated(parent, "FAILED")
        raise
    client.set_terminated(run_id, "FINISHED")
    # The parent ends with its latest stage (and reopens in effect when the next one logs under it).
    client.set_terminated(parent, "FINISHED")


@contextlib.contextmanager
def _journal_run(tags: dict, params: dict) -> Iterator[JournalRun]:
    """The run recorded for a replay (journal.JournalRun), closed FINISHED or FAILED as the body ends."""
    run = JournalRun(tracking_uri(), {"tags": dict(tags), "params": {k: str(v)[:6000] for k, v in params.items()}})
    try:
        yield run
    except BaseException:
        run.close("FAILED")
        raise
    run.close("FINISHED")


def replay(entry: dict, files: Path) -> str:
    """One journal entry's run into its store, under its pipeline's parent, with its own start and end times.

    A run an earlier, interrupted replay of the same entry left behind (tag journal_id) is deleted first.
    Args:
        entry: a JournalRun's entry; files: the folder of its kept artifacts.
    Returns:
        the run id.
    """
    client = _client(entry["uri"])
    exp_id = _experiment_id(client)
    for old in client.search_runs([exp_id], filter_string=f"tags.journal_id = '{entry['id']}'"):
        client.delete_run(old.info.run_id)
    parent = _parent_run(client, exp_id, entry["tags"])
    tags = {**entry["tags"], "mlflow.parentRunId": parent, "journal_id": entry["id"]}
    run_id = client.create_run(exp_id, start_time=entry["start_ms"], tags=tags).info.run_id
    _log_params(client, run_id, entry["params"])
    _log_dataset_inputs(client, run_id, entry["inputs"], entry.get("input_context", tags["stage"]))
    _log_metric_items(client, run_id, entry["metrics"])
    run = StageRun(client, run_id)
    for rel, artifact_path in entry["artifacts"]:
        run.log_artifact(files / rel, artifact_path)
    client.set_terminated(run_id, entry["status"], end_time=entry["end_ms"])
    client.set_terminated(parent, entry["status"], end_time=entry["end_ms"])
    return run_id


def flush_pending(*, wait: bool = True, pending: Path | None = None) -> int:
    """Replay the runs waiting for the store (journal.flush); 0 when it is not a sqlite file.

    Args:
        pending: the store's pending folder (default: the current store's, journal.pending_dir).
    """
    pending = pending or pending_dir(tracking_uri())
    return flush(pending, replay, wait=wait) if pending is not None else 0


def _timeline(t_enter: float, setup_s: float) -> tuple[float, float]:
    """A run's start-up and where its work began counting: (start-up s, perf_counter origin of its work).

    The process's first run: its imports (process start to runtime.run_stage, or to this run where no stage main
    was marked) and this run's MLflow set-up; its work is all the time since the stage's main began but that
    set-up, so a stage that works before it opens a run (the train stage: a run per model, once it is trained)
    counts that as work. A later run: its set-up, and its work since the run before it closed.
    """
    if _LAST_END:
        return setup_s, _LAST_END[0]
    mark = main_mark()
    imports_s, origin = mark if mark is not None else (process_age_s() - setup_s, t_enter)
    return imports_s + setup_s, origin


def pipeline_timing(pipeline: str | None = None) -> dict:
    """The finished stage runs of one pipeline execution (pipeline_id: one `make run`), from the store: each
    stage's start-up and work (stage_run's metrics) and the wall clock from the first run's start to the last's end.

    Returns:
        {"pipeline", "total_s", "startup_s", "work_s", "stages": {run name (+ its split): {"startup_s", "work_s"}}}:
        total_s holds DVC's own time between the stages, which neither part does; {} of stages when none finished.
    """
    flush_pending()  # the stage runs still waiting in the journal first
    client = _client()
    exp = client.get_experiment_by_name(EXPERIMENT)
    pid = pipeline or pipeline_id()
    query = f"tags.pipeline_id = '{pid}' and tags.kind = 'stage' and attributes.status = 'FINISHED'"
    runs = client.search_runs([exp.experiment_id], filter_string=query, max_results=10_000) if exp else []
    stages = {}
    for r in sorted(runs, key=lambda r: r.info.start_time):
        m, tags = r.data.metrics, r.data.tags
        if "stage_startup_s" in m and "stage_work_s" in m:
            key = "-".join(filter(None, (tags.get("mlflow.runName", r.info.run_id), tags.get("split"))))
            stages[key] = {"startup_s": m["stage_startup_s"], "work_s": m["stage_work_s"]}
    span = [(r.info.start_time, r.info.end_time) for r in runs if r.info.end_time]
    total = (max(e for _, e in span) - min(s for s, _ in span)) / 1000 if span else 0.0
    parts = {k: sum(s[k] for s in stages.values()) for k in ("startup_s", "work_s")}
    return {"pipeline": pid, "total_s": total, **parts, "stages": stages}


def download_model(uri: str, dst: Path) -> Path:
    """A model file from an MLflow artifact URI (runs:/<run_id>/model/<file>.pt) into dst.

    Raises:
        TrackingError: the URI cannot be downloaded (no such run or file, or the store is unreachable).
    """
    return _download(uri, dst)


def _download(uri: str, dst: Path) -> Path:
    """mlflow.artifacts.download_artifacts of `uri` into dst; TrackingError naming the URI and store if it fails."""
    import mlflow.artifacts

    try:
        return Path(
            mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(dst), tracking_uri=tracking_uri())
        )
    except Exception as err:  # MlflowException (no such run, model or alias) or the store's own errors
        why = (str(err).splitlines() or [type(err).__name__])[0]
        raise TrackingError(f"cannot download {uri} from {tracking_uri()}: {why}") from None


# ---- models in the MLflow Model Registry ------------------------------------------------------
PYFUNC_ARTIFACT = "weights"  # the train stage's .pt file inside the logged MLflow model
# the wrapper MLflow logs as "models from code" (a file path: this module never imports the modeling step)
PYFUNC_CODE = Path(__file__).resolve().parents[1] / "modeling" / "pyfunc_sampler.py"


def register_model(run: StageRun, model_file: Path, *, name: str, alias: str, example_p, tags: dict) -> dict:
    """Log a train-stage model file as an MLflow pyfunc model in `run` and register it as `name`@`alias`.

    The .pt file stays the source of truth (DVC versions it); the registered model wraps a copy with the
    network, schedule, normaliser and sampler, so mlflow.pyfunc.load_model("models:/<name>@<alias>").predict(p)
    returns candidate solutions. Loading a pyfunc model unpickles its wrapper (code): use it for models you
    trust; `trajdiff solve --model models:/...` only takes the weights-only .pt file out of it.

    Args:
        example_p: [k, P] physical parameters of a few instances (the input example and signature).
    Returns:
        {"name", "version", "alias", "model_uri", "run_id"}.
    """
    if run.run_id is None:
        raise ValueError("register_model logs into an open run: stage_run(..., live=True)")
    import mlflow
    import numpy as np
    import pandas as pd
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, ParamSchema, ParamSpec, Schema

    example = pd.DataFrame(np.asarray(example_p, float), columns=[f"p{i}" for i in range(np.shape(example_p)[1])])
    mlflow.set_tracking_uri(tracking_uri())
    with mlflow.start_run(run_id=run.run_id):
        signature = ModelSignature(  # declared, not inferred: inference warns about the int columns on every call
            inputs=Schema([ColSpec("double", c) for c in example.columns]),
            outputs=Schema([ColSpec("long", "row"), ColSpec("long", "sample_idx"), ColSpec("double", "x0")]),
            params=ParamSchema(
                [ParamSpec("n_samples", "long", 10), ParamSpec("seed", "long", 0), ParamSpec("guidance", "double", 4.0)]
            ),
        )
        info = mlflow.pyfunc.log_model(
            name="pyfunc",
            python_model=str(PYFUNC_CODE),  # models from code: no pickle
            artifacts={PYFUNC_ARTIFACT: str(model_file)},
            signature=signature,
            input_example=example,
            pip_requirements=["trajdiff"],
            registered_model_name=name,
            await_registration_for=0,
        )
    client = run.client
    version = info.registered_model_version
    client.set_registered_model_alias(name, alias, version)
    for k, v in tags.items():
        client.set_model_version_tag(name, version, k, str(v))
    return {
        "name": name,
        "version": int(version),
        "alias": alias,
        "model_uri": f"models:/{name}@{alias}",
        "run_id": run.run_id,
    }


def download_registered_weights(uri: str, dst: Path) -> Path:
    """The weights-only .pt file of a registered model (models:/<name>@<alias> or models:/<name>/<version>)."""
    local = _download(uri, dst)
    found = sorted((local / "artifacts").glob("*.pt"))
    if not found:
        raise TrackingError(f"{uri} holds no .pt weights under artifacts/ (not a trajdiff model)")
    return found[0]


def main(argv: list[str] | None = None) -> None:
    """`python -m trajdiff.infra.tracking`: replay the stage runs waiting in <store>.pending into MLflow."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--pending", type=Path, help="the pending folder (default: the project store's)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        n = flush_pending(pending=args.pending)
    except (RuntimeError, TimeoutError) as err:
        raise SystemExit(str(err)) from None
    if n:
        logger.info("%d stage runs replayed into MLflow", n)


if __name__ == "__main__":
    main()
