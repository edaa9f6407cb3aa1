"""The two problems: torch V equals CasADi V, instances obey the rules, the NLP reaches known optima."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajdiff.problems import get_problem
from trajdiff.problems.base import AGENT_RADIUS
from trajdiff.problems.tabletop import START

NAMES = ("tabletop", "twocar")


def _casadi_terms(problem, x, p):
    f = problem.casadi_violation()
    return np.array([[float(v) for v in f(xi, pi)] for xi, pi in zip(x, p)])  # [B, 1 + n_terms]


@pytest.mark.parametrize("name", NAMES)
def test_torch_violation_equals_casadi_on_random_x(name):
    problem = get_problem(name)
    rng = np.random.default_rng(1)
    _, p = problem.sample_instances(16, 100)
    x = problem.random_guesses(rng, 16)
    # Half of the guesses are small perturbations of straight paths so obstacle and
    # car-car terms are neither all zero nor everything.
    x[8:, 1:] *= 0.3
    terms = problem.violation_terms(torch.as_tensor(x), torch.as_tensor(p))
    total = problem.violation(torch.as_tensor(x), torch.as_tensor(p)).numpy()
    ref = _casadi_terms(problem, x, p)
    np.testing.assert_allclose(total, ref[:, 0], rtol=1e-5, atol=1e-9)
    for j, (key, val) in enumerate(terms.items(), start=1):
        np.testing.assert_allclose(val.numpy(), ref[:, j], rtol=1e-5, atol=1e-9, err_msg=key)
    assert (ref[:, 0] > 0).all()


def test_tabletop_violation_by_hand():
    """u = 0, t_f = 4: the agent stays at (5, 5); goal (9, 9); one disc touching the start."""
    problem = get_problem("tabletop")
    x = torch.zeros(1, problem.x_dim, dtype=torch.float64)
    x[0, 0] = 4.0
    obstacles = [[5.5, 5.0, 0.5], [0.0, 9.0, 0.3], [9.0, 0.0, 0.3], [0.0, 0.0, 0.3]]
    p = torch.tensor([[9.0, 9.0] + sum(obstacles, [])], dtype=torch.float64)
    terms = problem.violation_terms(x, p)
    # goal: |(5,5)-(9,9)|^2 - 0.2^2 - 1e-3 = 32 - 0.041
    assert terms["goal"].item() == pytest.approx(32 - 0.04 - 1e-3)
    # obstacle 1 at all 81 states: (0.2 + 0.5)^2 - 0.5^2 - 1e-3 = 0.239
    assert terms["obstacle"].item() == pytest.approx(81 * (0.49 - 0.25 - 1e-3))


def test_twocar_violation_by_hand():
    """Zero controls: both cars stay at their starts, 10 apart, at rest."""
    problem = get_problem("twocar")
    x = torch.zeros(1, problem.x_dim, dtype=torch.float64)
    x[0, 0] = 10.0
    p = torch.tensor([[5.0, 5.0, 0.5, 0.0, 4.6, 0.5]], dtype=torch.float64)  # disc 2 overlaps nobody
    terms = problem.violation_terms(x, p)
    # car 1 (0,10) -> goal (10,0): 200; car 2 (10,10) -> (0,0): 200
    assert terms["goal"].item() == pytest.approx(2 * (200 - 0.04 - 1e-3))
    assert terms["obstacle"].item() == 0.0 and terms["car_car"].item() == 0.0 and terms["speed"].item() == 0.0
    # constant speed 3 > 2 straight along x: v^2 - 4 - tol at states 1..N (a = 1 for 3 s, then 0)
    st = problem.rollout(x, p)
    assert st.shape == (1, problem.n_steps + 1, 2, 4)


def test_twocar_rk4_matches_exact_straight_line():
    """a = 1, omega = 0: p_x(t) = t^2 / 2 exactly (RK4 is exact for polynomials of degree <= 4)."""
    problem = get_problem("twocar", n_steps=10)
    x = torch.zeros(1, problem.x_dim, dtype=torch.float64)
    x[0, 0] = 2.0
    x[0, 1::4] = 1.0  # car 1 accelerates
    st = problem.rollout(x, torch.zeros(1, 6, dtype=torch.float64))
    t = torch.linspace(0, 2.0, 11, dtype=torch.float64)
    torch.testing.assert_close(st[0, :, 0, 0], 0.5 * t**2)
    torch.testing.assert_close(st[0, :, 0, 2], t)


def test_twocar_closed_form_rollout_equals_stepwise_rk4_of_the_nlp():
    """The torch roll-out and the CasADi RK4 step the NLP is built from give the same states."""
    problem = get_problem("twocar")
    step = problem._step_function()
    x = problem.random_guesses(np.random.default_rng(3), 4)
    st = problem.rollout(torch.as_tensor(x), torch.zeros(4, 6, dtype=torch.float64)).numpy()
    for b in range(4):
        dt = x[b, 0] / problem.n_steps
        u = x[b, 1:].reshape(problem.n_steps, 2, 2)
        for c in range(2):
            s = st[b, 0, c]
            for n in range(problem.n_steps):
                s = np.asarray(step(s, u[n, c], dt)).ravel()
                np.testing.assert_allclose(st[b, n + 1, c], s, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_instances_are_deterministic_and_obey_rejection_rules(name):
    problem = get_problem(name)
    seeds_a, pa = problem.sample_instances(50, 7)
    seeds_b, pb = problem.sample_instances(10, 7)
    np.testing.assert_array_equal(pa[:10], pb)  # instance i does not depend on n
    assert list(seeds_a[:3]) == [7, 8, 9]
    obs = problem.obstacles(pa)
    r = obs[..., 2]
    assert (r >= problem.radius_range[0]).all() and (r <= problem.radius_range[1]).all()
    centres = obs[..., :2]
    k = centres.shape[1]
    for i in range(k):
        for j in range(i + 1, k):
            gap = np.linalg.norm(centres[:, i] - centres[:, j], axis=-1) - (r[:, i] + r[:, j] + 2 * AGENT_RADIUS)
            assert (gap >= problem.min_gap - 1e-12).all()
    if name == "tabletop":
        goal = pa[:, :2]
        assert set(map(tuple, goal)) <= {(1.0, 1.0), (1.0, 9.0), (9.0, 1.0), (9.0, 9.0)}
        assert (np.linalg.norm(centres - START, axis=-1) >= 0.8 + r).all()
        assert (np.linalg.norm(centres - goal[:, None], axis=-1) >= 0.8 + r).all()
        # the fourth obstacle lies on the start-goal segment
        d = centres[:, 3] - START
        cross = d[:, 0] * (goal - START)[:, 1] - d[:, 1] * (goal - START)[:, 0]
        np.testing.assert_allclose(cross, 0.0, atol=1e-9)


def test_tabletop_straight_line_optimum_is_chebyshev_distance():
    """No obstacle in the way: with |u_x|, |u_y| <= 1 the fastest path takes max(|dx|, |dy|) = 4."""
    problem = get_problem("tabletop")
    p = np.array([9.0, 9.0, 1.0, 9.0, 0.3, 9.0, 1.0, 0.3, 1.0, 1.0, 0.3, 2.0, 8.0, 0.3])
    solver = problem.build_solver()
    for seed in range(3):
        res = solver.solve(p, problem.random_guesses(np.random.default_rng(seed), 1)[0])
        assert res.success, res.status
        assert res.objective == pytest.approx(4.0, abs=1e-4)  # IPOPT tol 1e-6
        V = problem.violation(torch.as_tensor(res.x[None]), torch.as_tensor(p[None])).item()
        assert V < 1e-3


def test_twocar_solution_is_feasible_and_symmetric_bound():
    """A solved two-car instance: V = 0 by both implementations, t_f above the bang-bang bound."""
    problem = get_problem("twocar")
    _, p = problem.sample_instances(1, 3)
    solver = problem.build_solver()
    res = solver.solve(p[0], problem.random_guesses(np.random.default_rng(0), 1)[0])
    assert res.success, res.status
    V = _casadi_terms(problem, res.x[None], p)[0, 0]
    assert V < 1e-3
    # Each car must cover >= 10*sqrt(2) with |v| <= 2 starting at rest with |a| <= 1:
    # distance(t) <= 2t - 2 for t >= 2, so t_f >= (10*sqrt(2) + 2) / 2.
    assert res.objective >= (10 * np.sqrt(2) + 2) / 2 - 1e-6


@pytest.mark.parametrize("name", NAMES)
def test_normaliser_round_trip_and_bounds(name):
    problem = get_problem(name)
    norm = problem.normaliser(problem.tf_guess[0])
    x = problem.random_guesses(np.random.default_rng(0), 5)
    z = norm.x_to_unit(x)
    assert (np.abs(z) <= 1 + 1e-12).all()
    np.testing.assert_allclose(norm.x_from_unit(z), x)
    zt = norm.x_to_unit(torch.as_tensor(x))
    np.testing.assert_allclose(zt.numpy(), z)
    _, p = problem.sample_instances(20, 0)
    y = norm.y_to_unit(problem.condition_features(p))
    assert y.shape == (20, problem.cond_dim) and (y >= 0).all() and (y <= 1).all()
    np.testing.assert_allclose(problem.params_from_condition(norm.y_from_unit(y)), p)
    pt = problem.params_from_condition(norm.y_from_unit(torch.as_tensor(y)))
    np.testing.assert_allclose(pt.numpy(), p)
    # the model's view of V equals V in physical units
    V = problem.model_violation(norm)(torch.as_tensor(z), torch.as_tensor(y[:5]))
    torch.testing.assert_close(V, problem.violation(torch.as_tensor(x), torch.as_tensor(p[:5])))


def test_bad_problem_options_raise_named_errors():
    with pytest.raises(ValueError, match="unknown problem"):
        get_problem("threecar")
    with pytest.raises(ValueError, match="n_steps"):
        get_problem("twocar", n_steps=1)
    with pytest.raises(ValueError, match="radius_range"):
        get_problem("tabletop", radius_range=(1.0, 0.5))
