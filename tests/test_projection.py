"""Terminal projection: lowers V, stays in the box, leaves feasible samples and steps=0 untouched."""

import numpy as np
import pytest
import torch

from trajdiff.generate import load_split, normalisation_from
from trajdiff.problems import get_problem
from trajdiff.projection import project


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_projection_lowers_v_of_infeasible_guesses_and_never_leaves_the_box(name, small_data):
    problem = get_problem(name)
    norm = normalisation_from(problem, small_data[name])
    _, p, _ = load_split(problem, small_data[name], "train")
    rng = np.random.default_rng(0)
    x0 = norm.x_from_unit(rng.uniform(-1, 1, size=(16, problem.x_dim)))  # hand-made: uniform in the box
    pp = p[rng.integers(len(p), size=16)]
    with torch.no_grad():
        v0 = problem.violation(torch.as_tensor(x0), torch.as_tensor(pp)).numpy()
    assert (v0 > 1e-2).all()
    res = project(problem, norm, x0, pp, steps=200, lr=0.02)
    z = norm.x_to_unit(res.x)
    assert (z >= -1 - 1e-12).all() and (z <= 1 + 1e-12).all()
    assert (res.violation <= v0).all() and np.median(res.violation / v0) < 0.2
    assert res.steps_taken.max() <= 200 and res.x.shape == x0.shape
    with torch.no_grad():  # the reported V is V of the returned x
        np.testing.assert_allclose(
            problem.violation(torch.as_tensor(res.x), torch.as_tensor(pp)).numpy(), res.violation, rtol=1e-12
        )


def test_zero_steps_and_feasible_samples_come_back_bit_for_bit(small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    x, p, _ = load_split(problem, small_data["tabletop"], "train")
    guesses = norm.x_from_unit(np.random.default_rng(1).uniform(-1, 1, size=(len(x), problem.x_dim)))
    same = project(problem, norm, guesses, p, steps=0)
    assert np.array_equal(same.x, guesses) and (same.steps_taken == 0).all()
    with torch.no_grad():
        v = problem.violation(torch.as_tensor(x), torch.as_tensor(p)).numpy()
    done = v < 1e-4  # IPOPT optima: already feasible
    assert done.any()
    res = project(problem, norm, x, p, steps=50)
    assert np.array_equal(res.x[done], x[done]) and (res.steps_taken[done] == 0).all()
    with pytest.raises(ValueError, match="steps must be >= 0"):
        project(problem, norm, x, p, steps=-1)
