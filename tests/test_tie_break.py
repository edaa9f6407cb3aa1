"""generate's second phase (issue #10): t_f stays at the min-t_f optimum, V stays feasible, effort drops."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pandas as pd
import pytest
import torch

from trajdiff.dataset.generate import generate
from trajdiff.problems import get_problem
from trajdiff.problems.nlp import tie_break_objective
from trajdiff.solving.parallel import SolverSpec


def _objective_value(kind, u):
    """tie_break_objective evaluated on controls u [N, C] (x = (t_f, u row by row))."""
    N, C = u.shape
    w = ca.SX.sym("w", 1 + N * C)
    f = ca.Function("f", [w], [tie_break_objective(w, x_dim=1 + N * C, n_channels=C, kind=kind)])
    return float(f(np.concatenate([[7.0], u.ravel()])))


def test_tie_break_objectives_by_hand():
    u = np.array([[1.0, 0.0], [0.0, -1.0], [1.0, 1.0]])  # 3 steps x 2 channels, stored step by step
    assert _objective_value("effort", u) == pytest.approx(4.0 / 6)  # (1 + 0 + 0 + 1 + 1 + 1) / 6
    # steps' differences: (-1, -1), (1, 2) -> (1 + 1 + 1 + 4) / 4; plus 0.1 * effort
    assert _objective_value("smooth", u) == pytest.approx(7.0 / 4 + 0.1 * 4.0 / 6)
    with pytest.raises(ValueError, match="tie_break"):
        _objective_value("none", u)


@pytest.mark.parametrize("kind", ["effort", "smooth"])
def test_second_phase_keeps_tf_and_feasibility_and_lowers_its_objective(kind):
    problem = get_problem("twocar")
    _, p = problem.sample_instances(1, 3)
    guess = problem.random_guesses(np.random.default_rng(0), 1)[0]
    plain = problem.build_solver().solve(p[0], guess)
    broken = problem.build_solver(tie_break=kind).solve(p[0], guess)
    assert plain.success and broken.success and plain.tie_break == ""
    assert not broken.tie_break.startswith("failed"), broken.tie_break
    assert broken.x[0] == pytest.approx(plain.x[0], rel=1e-6)  # the min-t_f optimum's t_f, unchanged
    assert broken.objective == pytest.approx(plain.objective, rel=1e-6)
    V = problem.violation(torch.as_tensor(broken.x[None]), torch.as_tensor(p)).item()
    assert V < 1e-3
    u_plain = plain.x[1:].reshape(problem.n_steps, problem.n_channels)
    u_broken = broken.x[1:].reshape(problem.n_steps, problem.n_channels)
    assert _objective_value(kind, u_broken) < _objective_value(kind, u_plain) - 1e-4


def test_generate_records_the_second_phase(tmp_path):
    problem = get_problem("twocar")
    kw = dict(n_train=2, n_val=1, n_test=1, starts=2, test_starts=1, seed=5, dedupe_tol=1e-3, progress=False)
    metrics, _ = generate(
        problem, SolverSpec.for_problem(problem, tie_break="effort"), tmp_path / "tb", workers=1, **kw
    )
    attempts = pd.read_parquet(tmp_path / "tb" / "attempts.parquet")
    ran = attempts.tie_break_status != ""
    assert ran.sum() == attempts.success.sum() > 0  # every successful start got a second phase
    assert metrics["tie_break"] == "effort" and 0 < metrics["tie_break_success_rate"] <= 1
    plain, _ = generate(problem, SolverSpec("twocar"), tmp_path / "plain", workers=1, **kw)
    assert "tie_break_status" not in pd.read_parquet(tmp_path / "plain" / "attempts.parquet").columns
    assert "tie_break" not in plain
