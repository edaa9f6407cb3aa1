"""A problem defined outside trajdiff (tests/plugins/double_integrator.py) runs through the real pipeline.

It is registered only by params (problem.dint.implementation), with no edit of src/ or stages/:
dvc repro of its val evaluation runs generate -> gt_violation -> train (both arms) -> sample -> project -> evaluate.
"""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest
import torch
import yaml
from conftest import BIN, ROOT, run_cmd

from trajdiff.infra.config import render_profile, validate
from trajdiff.problems import PROBLEMS, get_problem

PLUGINS = ROOT / "tests" / "plugins"
IMPL = "double_integrator:DoubleIntegrator"


def _dint_params() -> dict:
    raw = render_profile("smoke")
    raw["problems"], raw["seeds"] = ["dint"], [0]
    raw["problem"] = {"dint": {"n_steps": 10, "radius_range": [0.5, 1.0], "implementation": IMPL}}
    raw["generate"] = {
        "dint": {**raw["generate"]["tabletop"], "n_train": 10, "n_val": 2, "n_test": 3, "starts": 2, "test_starts": 2}
    }
    raw["sample_sizes"] = {"dint": {"n_test_problems": 3, "n_samples": 2, "n_val_problems": 4, "n_val_samples": 2}}
    raw["warmstart"] = {"dint": {"n_problems": 2, "n_samples": 2, "order_seed": 0}}
    raw["sampling"]["guidance"] = {"dint": 1.0}
    raw["sampling"]["violation_guidance"] = {"dint": {"last_steps": 5, "scale": 0.5, "max_move": 0.05}}
    raw["train"]["per_problem"] = {}  # the profile's overrides name problems this project does not have
    raw["projection"]["per_problem"] = {}
    return raw


def test_plugin_problem_agrees_between_casadi_and_torch(monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    problem = get_problem("dint", implementation=IMPL)
    assert PROBLEMS["dint"] is type(problem)
    rng = np.random.default_rng(0)
    p = np.stack([problem.sample_instance(rng) for _ in range(5)])
    x = problem.random_guesses(rng, 5)
    v_torch = problem.violation(torch.as_tensor(x), torch.as_tensor(p)).numpy()
    f = problem.casadi_violation()
    v_casadi = np.array([float(f(xi, pi)[0]) for xi, pi in zip(x, p)])
    np.testing.assert_allclose(v_torch, v_casadi, rtol=1e-9, atol=1e-9)
    res = problem.build_solver().solve(p[0], x[0])
    assert res.success and problem.violation(torch.as_tensor(res.x[None]), torch.as_tensor(p[:1])).item() < 1e-3


def test_bad_implementation_names_what_is_wrong():
    raw = _dint_params()
    raw["problem"]["dint"]["implementation"] = "no module here"
    with pytest.raises(ValueError, match="implementation"):
        validate(raw)
    with pytest.raises(ValueError, match="cannot import problem implementation 'nosuchmodule:X'"):
        get_problem("dint", implementation="nosuchmodule:X")
    with pytest.raises(ValueError, match="unknown problem 'dint2'"):
        get_problem("dint2")


@pytest.mark.slow
def test_plugin_problem_runs_through_the_pipeline(tmp_path):
    proj = tmp_path / "proj"
    proj.mkdir()
    for item in ("dvc.yaml", "stages", "src", "profiles", ".gitignore", ".dvcignore"):
        src = ROOT / item
        (shutil.copytree if src.is_dir() else shutil.copy)(src, proj / item)
    (proj / "params.yaml").write_text(yaml.safe_dump(_dint_params(), sort_keys=False))
    env = dict(
        os.environ,
        PATH=f"{BIN}:{os.environ['PATH']}",
        PYTHONPATH=str(PLUGINS),
        OMP_NUM_THREADS="1",
        MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path / 'mlflow.db'}",
        TRAJDIFF_PIPELINE_ID="plugin-test",
    )
    run_cmd(["git", "init", "-q", "-b", "main"], proj, env)
    run_cmd([str(BIN / "dvc"), "init", "-q"], proj, env)
    log = run_cmd([str(BIN / "dvc"), "repro", "evaluate@dint-val"], proj, env)
    for stage in (
        "generate@dint",
        "gt_violation@dint",
        "train@dint",
        "sample@dint-constrained-0-val",
        "sample@dint-vanilla-0-val",
        "sample_uniform@dint-val",
        "evaluate@dint-val",
    ):
        assert f"Running stage '{stage}'" in log
    assert "-test'" not in log  # the val evaluation runs no test stage
    t1 = json.loads((proj / "tables/val/dint/table1.json").read_text())["table1"]
    raw_arms = {"constrained", "vanilla", "uniform", "nearest"}
    assert set(t1) == raw_arms | {
        "constrained_proj",
        "vanilla_proj",
        "uniform_proj",
        "nearest_proj",
        "constrained_guided",
        "vanilla_guided",
        "constrained_guided_proj",
        "vanilla_guided_proj",
    }
    assert all(d["pooled"]["n"] == 4 * 2 and math.isfinite(d["pooled"]["mean"]) for d in t1.values())
    assert (proj / "models/dint/constrained-0.pt").exists()
