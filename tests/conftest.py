"""Shared fixtures: a small real data set generated once per test session."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from trajdiff.generate import generate
from trajdiff.problems import get_problem
from trajdiff.solve import SolverSpec

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _isolated_mlflow(tmp_path_factory, monkeypatch):
    """Every test logs to its own throw-away MLflow store, never the project's."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}")


@pytest.fixture(scope="session")
def small_data(tmp_path_factory) -> dict[str, Path]:
    """Real NLP solutions for a few instances of each problem (1 worker)."""
    root = tmp_path_factory.mktemp("data")
    out = {}
    for name in ("tabletop", "twocar"):
        problem = get_problem(name)
        generate(problem, SolverSpec(name), root / name, n_train=6, n_val=2, n_test=2, starts=3, test_starts=2,
                 seed=0, dedupe_tol=1e-3, workers=1, progress=False)
        out[name] = root / name
    return out


def pytest_configure(config):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
