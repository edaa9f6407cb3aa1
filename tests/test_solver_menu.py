"""The warm-start solver menu: settings validated in params, bad options refused before any solve, the fall-back."""

import numpy as np
import pandas as pd
import pytest

from trajdiff.evaluation.warmstart import arm_solvers, warm_start
from trajdiff.infra.config import ParamsError, render_profile, validate
from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec, check_spec, solve_many


@pytest.fixture(scope="module")
def tabletop():
    problem = get_problem("tabletop", n_steps=20)
    _, p = problem.sample_instances(2, 123)
    x0 = problem.random_guesses(np.random.default_rng(0), 2)
    return problem, p, x0


def _params(**changes) -> dict:
    raw = render_profile("default")
    for path, value in changes.items():
        *head, last = path.split(".")
        node = raw
        for key in head:
            node = node[key]
        node[last] = value
    return raw


def test_the_default_profile_has_a_menu_and_every_choice_is_on_it():
    params = validate(_params())
    assert "ipopt" in params.solver.settings and not params.solver.settings["ipopt"].fallback
    for wp in params.warmstart.values():
        assert set(wp.solvers.values()) <= set(params.solver.settings)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"warmstart.tabletop.solvers": {"uniform": "nope"}}, "'nope' is not in solver.settings"),
        ({"warmstart.tabletop.solvers": {"unknown_arm": "ipopt"}}, "'unknown_arm' is not a registered arm"),
        ({"solver.settings": {"fast": {"method": "ipopt"}}}, "needs an entry 'ipopt'"),
        ({"solver.settings.ipopt": {"method": "snopt"}}, "solver.settings.ipopt.method"),
        ({"solver.settings.ipopt": {"method": "ipopt", "option": {}}}, "solver.settings.ipopt.option"),
    ],
)
def test_bad_menus_are_refused_with_the_key(changes, message):
    with pytest.raises(ParamsError, match=message):
        validate(_params(**changes))


def test_an_option_casadi_does_not_know_is_one_error_naming_the_setting(tabletop):
    problem = tabletop[0]
    bogus = SolverSpec.for_problem(problem, options={"ipopt": {"mu_inital": 1e-4}})
    with pytest.raises(ValueError, match=r"solver.settings.typo: .*No such IPOPT option: mu_inital"):
        check_spec(bogus, "solver.settings.typo")
    with pytest.raises(ValueError, match="solver.settings.qp: .*Plugin 'nope' is not found"):
        check_spec(SolverSpec.for_problem(problem, method="sqpmethod", options={"qpsol": "nope"}), "solver.settings.qp")


def test_nested_plugin_options_are_casadis_dotted_keys(tabletop):
    problem = tabletop[0]
    nested = SolverSpec.for_problem(problem, options={"ipopt": {"mu_init": 1e-4}, "print_time": False})
    dotted = SolverSpec.for_problem(problem, options={"ipopt.mu_init": 1e-4, "print_time": False})
    assert nested == dotted


def test_a_failed_solve_falls_back_to_ipopt_defaults(tabletop):
    problem, p, x0 = tabletop
    starved = {"ipopt": {"max_iter": 2}}  # two iterations cannot converge from a random guess
    alone = SolverSpec.for_problem(problem, options=starved).build().solve(p[0], x0[0])
    assert not alone.success and not alone.fallback
    saved = SolverSpec.for_problem(problem, options=starved, fallback=True).build().solve(p[0], x0[0])
    plain = problem.build_solver().solve(p[0], x0[0])
    assert saved.success and saved.fallback
    assert saved.status == f"{alone.status} -> fallback: {plain.status}"
    assert saved.iterations == alone.iterations + plain.iterations
    np.testing.assert_array_equal(saved.x, plain.x)  # the fall-back solves from the same guess, deterministically
    good = SolverSpec.for_problem(problem, fallback=True).build().solve(p[0], x0[0])
    assert good.success and not good.fallback and good.iterations == plain.iterations


def test_one_spec_per_task_gives_each_task_its_own_solver_in_any_worker_count(tabletop):
    problem, p, x0 = tabletop
    specs = [SolverSpec.for_problem(problem), SolverSpec.for_problem(problem, options={"ipopt": {"mu_init": 1e-3}})]
    tasks = [specs[i % 2] for i in range(4)]
    P, X0 = np.repeat(p, 2, 0), np.repeat(x0, 2, 0)
    one = solve_many(tasks, P, X0, workers=1, progress=False)
    two = solve_many(tasks, P, X0, workers=2, chunk_size=1, progress=False)
    for a, b, spec, pp, xx in zip(one, two, tasks, P, X0):
        alone = spec.build().solve(pp, xx)
        assert a.iterations == b.iterations == alone.iterations
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.x, alone.x)
    with pytest.raises(ValueError, match="3 solver specs for 4 tasks"):
        solve_many(tasks[:3], P, X0, progress=False)


def test_warm_start_solves_each_arm_with_its_setting_and_records_it(tabletop):
    problem, p, x0 = tabletop
    params = validate(_params(**{"warmstart.tabletop.solvers": {"uniform_proj": "ipopt_mu3"}}))
    solvers = arm_solvers(
        problem, params.solver, params.warmstart["tabletop"].solvers, ["uniform", "uniform_proj"], max_iter=500
    )
    assert solvers["uniform"][0] == "ipopt" and solvers["uniform_proj"][0] == "ipopt_mu3"
    starts = pd.DataFrame(
        {
            "problem_id": [0, 0, 1, 1],
            "method": ["uniform", "uniform_proj", "uniform", "uniform_proj"],
            "model_seed": [0, 0, 0, 0],
            "sample_idx": [0, 0, 0, 0],
            "x": list(np.repeat(x0, 2, 0)),
            "solve_order": [0, 1, 2, 3],
        }
    )
    problems = pd.DataFrame({"problem_id": [0, 1]}).assign(**problem.param_columns(p))
    table = warm_start(
        problem, solvers, starts, problems, {}, pd.Series({0: 10.0, 1: 10.0}), workers=1, progress=False
    ).to_pandas()
    assert table.solver.tolist() == ["ipopt", "ipopt_mu3", "ipopt", "ipopt_mu3"]
    mu3 = solvers["uniform_proj"][1].build().solve(p[0], x0[0])
    assert table.iterations[1] == mu3.iterations
    assert not table.fallback.any()
