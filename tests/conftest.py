"""Shared fixtures: a small real data set generated once per test session."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from trajdiff.dataset.generate import generate
from trajdiff.infra.config import render_profile
from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec

torch.set_num_threads(1)  # tiny test models: intra-op threads only add contention on 2 cores
ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _isolated_mlflow(tmp_path_factory, monkeypatch):
    """Every test logs to its own throw-away MLflow store, never the project's, live (a test reads its runs at
    once); the e2e project (`project`) and tests/test_journal.py log as a pipeline does, deferred."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}")
    monkeypatch.setenv("TRAJDIFF_MLFLOW_LOGGING", "direct")


@pytest.fixture(scope="session")
def small_data(tmp_path_factory) -> dict[str, Path]:
    """Real NLP solutions for a few instances of each problem (1 worker)."""
    root = tmp_path_factory.mktemp("data")
    out = {}
    for name in ("tabletop", "twocar"):
        problem = get_problem(name)
        generate(
            problem,
            SolverSpec(name),
            root / name,
            n_train=6,
            n_val=2,
            n_test=2,
            starts=3,
            test_starts=2,
            seed=0,
            dedupe_tol=1e-3,
            workers=1,
            progress=False,
        )
        out[name] = root / name
    return out


def pytest_configure(config):
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _tiny_params() -> dict:
    raw = render_profile("smoke")
    raw["problems"] = ["tabletop"]
    raw["seeds"] = [0]
    raw["generate"]["tabletop"].update(n_train=8, n_val=2, n_test=3, starts=2, test_starts=2)
    raw["sample_sizes"]["tabletop"].update(n_test_problems=3, n_samples=2, n_val_problems=4, n_val_samples=1)
    raw["warmstart"]["tabletop"].update(n_problems=2, n_samples=2)
    return raw


def flush_journal(proj, env) -> str:
    """`python -m trajdiff.infra.tracking`: wait for the stage runs still to be replayed into the store."""
    return run_cmd([str(BIN / "python"), "-m", "trajdiff.infra.tracking"], proj, env)


def run_cmd(cmd, cwd, env, timeout=900) -> str:
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{cmd} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout + out.stderr


@pytest.fixture(scope="session")
def project(tmp_path_factory):
    """A git + DVC project with the real stages, run once with `dvc repro` and committed."""
    root = tmp_path_factory.mktemp("e2e")
    proj = root / "proj"
    proj.mkdir()
    for item in ("dvc.yaml", "stages", "src", "profiles", ".gitignore", ".dvcignore"):
        src = ROOT / item
        if src.exists():
            (shutil.copytree if src.is_dir() else shutil.copy)(src, proj / item)
    (proj / "params.yaml").write_text(yaml.safe_dump(_tiny_params(), sort_keys=False))
    uri = f"sqlite:///{root / 'mlflow.db'}"
    audit = root / "audit"  # every stage process records the files it reads (tests/audit/sitecustomize.py)
    audit.mkdir()
    env = dict(
        os.environ,
        PATH=f"{BIN}:{os.environ['PATH']}",
        TRAJDIFF_PIPELINE_ID="e2e-test",
        TRAJDIFF_AUDIT_DIR=str(audit),
        PYTHONPATH=str(ROOT / "tests" / "audit"),
        OMP_NUM_THREADS="1",
        MLFLOW_TRACKING_URI=uri,
        TRAJDIFF_MLFLOW_LOGGING="deferred",  # as `make run` logs: each stage's run replayed by a detached flusher
        GIT_AUTHOR_NAME="t",
        GIT_AUTHOR_EMAIL="t@t",
        GIT_COMMITTER_NAME="t",
        GIT_COMMITTER_EMAIL="t@t",
    )
    run_cmd(["git", "init", "-q", "-b", "main"], proj, env)
    run_cmd([str(BIN / "dvc"), "init", "-q"], proj, env)
    estimate = root / "estimate.json"  # what `make run` prints before the pipeline (the calibration is not audited)
    no_audit = {k: v for k, v in env.items() if k != "TRAJDIFF_AUDIT_DIR"}
    estimate_log = run_cmd([str(BIN / "python"), "-m", "trajdiff.estimate", "--json", str(estimate)], proj, no_audit)
    t0 = time.perf_counter()
    log = run_cmd([str(BIN / "dvc"), "repro"], proj, env)
    repro_s = time.perf_counter() - t0
    flush_journal(proj, env)  # as `make run` does after `dvc repro`: every stage's run is in the store
    run_cmd(["git", "add", "-A"], proj, env)
    run_cmd(["git", "commit", "-qm", "tiny pipeline"], proj, env)
    audited = sorted(audit.glob("*.json"))
    env.pop("TRAJDIFF_AUDIT_DIR")
    return {
        "dir": proj,
        "env": env,
        "log": log,
        "uri": uri,
        "audit": audited,
        "estimate": json.loads(estimate.read_text()),
        "estimate_log": estimate_log,
        "repro_s": repro_s,
    }


def train_params(**over):
    """config.TrainParams with small-test defaults (epochs 1, batch 16, lr 1e-3, checkpoints every epoch)."""
    from trajdiff.infra.config import TrainParams

    base = dict(
        epochs=1,
        batch_size=16,
        lr=1e-3,
        lr_schedule="constant",
        warmup_steps=0,
        lr_min_ratio=0.0,
        grad_clip=1.0,
        precision="fp32",
        ema_decay=0.995,
        p_uncond=0.1,
        log_every=50,
        val_every=1,
        checkpoint_every_epochs=1,
    )
    return TrainParams(**{**base, **over})


def fit(
    model,
    schedule,
    *,
    x_train,
    y_train,
    x_val=None,
    y_val=None,
    violation_fn=None,
    mu_curve=None,
    loss_kwargs=None,
    seed=0,
    checkpoint_path=None,
    checkpoint_every_steps=None,
    extra_state=None,
    max_steps=None,
    on_log=None,
    **train,
):
    """Train with the Trainer as the train stage does; returns fit()'s summary plus the trainer."""
    from trajdiff.diffusion.losses import HybridLoss
    from trajdiff.diffusion.trainer import TrainData, Trainer

    kw = dict(loss_kwargs or {})
    loss = HybridLoss(
        schedule,
        prediction=kw.pop("prediction", "eps"),
        p_uncond=train.get("p_uncond", 0.1),
        violation_fn=violation_fn,
        mu_curve=mu_curve,
        **kw,
    )
    trainer = Trainer(
        model,
        schedule,
        loss,
        TrainData(x_train, y_train, x_val, y_val),
        train_params(**train),
        seed=seed,
        checkpoint_path=checkpoint_path,
        checkpoint_every_steps=checkpoint_every_steps,
        extra_state=extra_state,
    )
    return {**trainer.fit(max_steps=max_steps, on_log=on_log, progress=False), "trainer": trainer}
