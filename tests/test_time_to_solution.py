"""Table 3, time to solution: the timing and gap bookkeeping, the persistent solver pool, one tiny real run."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from trajdiff.evaluation.time_to_solution import (
    ArmRun,
    boot_medians,
    per_run,
    plot_curves,
    run_metrics,
    run_table,
    summarise,
    with_gaps,
)
from trajdiff.online.instance import OnlineProjection, OnlineSampling, UniformGuesses, make_params, solve_online
from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec, solve_many
from trajdiff.solving.pool import SolverPool

INF = np.inf
OBSTACLES = [[6.5, 6.5, 0.6], [7.5, 5.2, 0.5], [5.3, 7.6, 0.4], [8.0, 8.0, 0.3]]


def test_run_metrics_by_hand():
    # solves in submission order; by end time: 10 ms infeasible, 30 ms gap 5 %, 40 ms gap 0.8 %, 60 ms gap 0
    t = np.array([0.030, 0.010, 0.060, 0.040])
    gap = np.array([0.05, INF, 0.0, 0.008])
    m = run_metrics(t, gap)
    assert m == {"t_first_feasible_s": 0.030, "t_within_1pct_s": 0.040, "gap_at_20ms": INF, "gap_at_50ms": 0.008}
    # a solve ending exactly at the budget counts; NaN gaps are infeasible too
    m = run_metrics(np.array([0.02, 0.05]), np.array([0.2, np.nan]))
    assert m == {"t_first_feasible_s": 0.02, "t_within_1pct_s": INF, "gap_at_20ms": 0.2, "gap_at_50ms": 0.2}
    none = run_metrics(np.array([0.001, 0.002]), np.array([INF, INF]))
    assert all(v == INF for v in none.values())


def _events(rows) -> pd.DataFrame:
    cols = ["problem_id", "arm", "model_seed", "t_end_s", "feasible", "objective"]
    return pd.DataFrame(rows, columns=cols)


def test_gaps_take_the_best_of_the_data_and_of_every_arm():
    ev = _events(
        [
            (1, "uniform", 0, 0.01, True, 10.5),
            (1, "constrained", 0, 0.02, True, 9.9),  # beats the data generator's 10.0
            (1, "constrained", 0, 0.03, False, np.nan),
            (2, "uniform", 0, 0.01, True, 4.0),  # the data's 3.0 stays the best
        ]
    )
    out = with_gaps(ev, pd.Series({1: 10.0, 2: 3.0}))
    np.testing.assert_allclose(out.best_known, [9.9, 9.9, 9.9, 3.0])
    np.testing.assert_allclose(out.gap, [0.6 / 9.9, 0.0, INF, 1.0 / 3.0])


def test_summary_medians_best_arms_and_ratio_by_hand():
    rows = []
    # constrained (2 seeds): within 1 % at 10 ms on every instance; uniform (1 seed): at 20, 40, 60 ms
    for pid in (1, 2, 3):
        for seed in (0, 1):
            rows.append((pid, "constrained", seed, 0.010, True, 1.0))
        rows.append((pid, "uniform", 0, 0.020 * (2 * pid - 1), True, 1.0))
        rows.append((pid, "uniform", 0, 0.005, True, 1.5))  # feasible first, 50 % gap
    ev = with_gaps(_events(rows), pd.Series({1: 1.0, 2: 1.0, 3: 1.0}))
    runs = per_run(ev)
    assert len(runs) == 9
    head, curves = summarise(ev, n_boot=200, n_grid=8)
    assert head["constrained"] == {
        "t_first_feasible_s": 0.010,
        "t_within_1pct_s": 0.010,
        "gap_at_20ms": 0.0,
        "gap_at_50ms": 0.0,
    }
    u = head["uniform"]
    assert u["t_first_feasible_s"] == 0.005 and u["t_within_1pct_s"] == pytest.approx(0.060)  # median of 20, 60, 100
    assert u["gap_at_20ms"] == u["gap_at_50ms"] == 0.5  # the optimum by then on instance 1 only: (0, 0.5, 0.5)
    assert (head["best_learned"], head["best_baseline"]) == ("constrained", "uniform")
    ratio = head["ratio_within_1pct"]
    assert ratio["estimate"] == pytest.approx(0.010 / 0.060)
    assert ratio["lo"] <= ratio["estimate"] <= ratio["hi"] and ratio["hi"] <= 0.5
    assert curves["t_s"].shape == (8,) and curves["constrained"]["median"][0] == INF  # nothing ended by 1 ms
    assert curves["constrained"]["median"][-1] == 0.0


def test_gap_at_a_budget_is_the_median_over_instances():
    rows = []
    for pid, t_best in ((1, 0.010), (2, 0.030), (3, 0.060)):  # the optimum found by 20 ms on one instance only
        rows += [(pid, "uniform", 0, 0.005, True, 1.5), (pid, "uniform", 0, t_best, True, 1.0)]
    head, _ = summarise(with_gaps(_events(rows), pd.Series(dtype=float)), n_boot=50, n_grid=4)
    assert head["uniform"]["gap_at_20ms"] == pytest.approx(0.5)  # gaps (0, 0.5, 0.5)
    assert head["uniform"]["gap_at_50ms"] == 0.0  # gaps (0, 0, 0.5)
    assert head["best_learned"] is None and head["ratio_within_1pct"] == {"estimate": None, "lo": None, "hi": None}


def test_boot_medians_pool_the_drawn_seeds_at_the_drawn_instances():
    m = np.arange(6, dtype=float).reshape(2, 3, 1)  # seeds x instances
    idx_s = np.array([[0, 0], [1, 1], [0, 1]])
    idx_p = np.array([[0, 1, 2], [2, 2, 2], [0, 0, 1]])
    np.testing.assert_allclose(boot_medians(m, idx_s, idx_p)[:, 0], [1.0, 5.0, 2.0])


@pytest.fixture(scope="module")
def tabletop20():
    problem = get_problem("tabletop", n_steps=20)
    ids, p = problem.sample_instances(2, 4_321)
    return problem, ids, p


def test_the_pool_solves_as_in_this_process(tabletop20):
    problem, _, p = tabletop20
    spec = SolverSpec.for_problem(problem)
    x0 = problem.normaliser().x_from_unit(np.random.default_rng(0).uniform(-1, 1, (3, problem.x_dim)))
    tasks = [(spec, p[i % 2], x) for i, x in enumerate(x0)]
    ref = solve_many(spec, np.stack([t[1] for t in tasks]), x0, workers=1, progress=False)
    with SolverPool([spec], workers=1) as here, SolverPool([spec], workers=2) as pool:
        for got in (here.solve(tasks, 0.0), pool.solve(tasks, 0.0), pool.solve(tasks, 0.0)):  # the pool is reused
            assert sorted(i for _, i, _ in got) == [0, 1, 2]
            assert [w for w, _, _ in got] == sorted(w for w, _, _ in got)  # finishing order
            for _, i, r in got:
                assert r.success == ref[i].success and r.iterations == ref[i].iterations
                np.testing.assert_allclose(r.x, ref[i].x, rtol=1e-9, atol=1e-12)


def test_solve_online_with_a_pool_finds_what_it_finds_without():
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    plain = solve_online(problem, p, model_path=None, n_samples=3, seed=1)
    with SolverPool([SolverSpec.for_problem(problem)]) as pool:
        pooled = solve_online(problem, p, model_path=None, n_samples=3, seed=1, pool=pool)
    np.testing.assert_array_equal(plain.candidates, pooled.candidates)
    assert pooled.n_converged == plain.n_converged
    np.testing.assert_allclose([o.objective for o in pooled.optima], [o.objective for o in plain.optima], rtol=1e-8)


def test_a_tiny_real_table(tabletop20, tmp_path):
    problem, ids, p = tabletop20
    spec, uniform = SolverSpec.for_problem(problem), UniformGuesses(problem.normaliser())
    arms = {
        "uniform": ArmRun("uniform", {0: uniform}, OnlineSampling(), OnlineProjection(), spec),
        "uniform_proj": ArmRun("uniform_proj", {0: uniform}, OnlineSampling(), OnlineProjection(steps=50), spec),
    }
    with SolverPool([spec]) as pool:
        ev = run_table(problem, pool, arms, ids, p, k=2, order_seed=3)
    assert len(ev) == 2 * 2 * 2 and set(ev.arm) == set(arms)
    assert sorted(ev.run_order.unique()) == [0, 1, 2, 3]
    assert (ev.groupby("run_order").problem_id.nunique() == 1).all()  # one instance at a time
    assert list(ev.drop_duplicates("run_order").problem_id) == [ids[0], ids[0], ids[1], ids[1]]
    assert (ev.sample_s <= ev.ready_s).all() and (ev.ready_s < ev.t_end_s).all()
    raw = ev[ev.arm == "uniform"]
    assert (raw.ready_s - raw.sample_s < 0.01).all()  # no projection in the raw arm
    assert ev.feasible.any() and (ev.objective.notna() == ev.feasible).all()
    ev = with_gaps(ev, pd.Series(dtype=float))
    assert (ev.gap[ev.feasible] >= 0).all() and ev.gap[ev.feasible].min() == 0.0
    head, curves = summarise(ev, n_boot=100)
    for arm in arms:
        h = head[arm]
        assert h["t_first_feasible_s"] is None or h["t_first_feasible_s"] <= (h["t_within_1pct_s"] or np.inf)
    assert head["best_baseline"] in arms and head["best_learned"] is None
    assert plot_curves(curves, tmp_path / "t3.png").stat().st_size > 0


def test_the_report_shows_table3_only_where_the_stage_ran(tmp_path):
    from trajdiff.infra.io import write_json
    from trajdiff.report.table3 import table3_section

    assert table3_section(["tabletop"], root=tmp_path) == []
    arm = {"t_first_feasible_s": 0.012, "t_within_1pct_s": 0.0305, "gap_at_20ms": None, "gap_at_50ms": 0.004}
    head = {
        "constrained": arm,
        "uniform": {**arm, "t_within_1pct_s": None},
        "best_learned": "constrained",
        "best_baseline": "uniform",
        "ratio_within_1pct": {"estimate": 0.5, "lo": 0.25, "hi": 0.75},
        "k": 4,
        "n_problems": 100,
        "workers": 2,
        "machine": {"machine.cpu": "X", "machine.isa": "AMX", "machine.cores": "2"},
    }
    write_json({"twocar": head}, tmp_path / "tables/test/twocar/time_to_solution.json")
    text = "\n".join(table3_section(["tabletop", "twocar"], root=tmp_path))
    assert "| twocar | constrained | 12.0 | 30.5 | ∞ | 0.40 % |" in text
    assert "| twocar | uniform | 12.0 | never | ∞ | 0.40 % |" in text
    assert "| twocar | constrained / uniform, within 1 % ms, 95 % CI | | 0.50× [0.25, 0.75] | | |" in text
    assert "tabletop |" not in text and "k = 4" in text and "X (AMX, 2 cores)" in text
    assert "anytime curves" not in text  # no figure file yet


@pytest.mark.slow
def test_the_stage_writes_table3_and_the_report_shows_it(project):
    import json

    proj = project["dir"]
    tp = yaml_params(proj)["time_to_solution"]["tabletop"]
    ev = pd.read_parquet(proj / "tables/test/tabletop/time_to_solution.parquet")
    seeded = {"constrained", "constrained_proj"}
    runs = ev.drop_duplicates(["problem_id", "arm", "model_seed"])
    assert len(ev) == len(runs) * tp["k"] and ev.problem_id.nunique() == tp["n_problems"]
    assert set(ev.arm) == set(tp["arms"]) and set(ev[ev.arm.isin(seeded)].model_seed) == {0}
    assert (ev.t_end_s > ev.ready_s).all() and (ev.gap[ev.feasible] >= 0).all()
    head = json.loads((proj / "metrics/headline/time_to_solution_tabletop.json").read_text())["tabletop"]
    assert set(tp["arms"]) <= set(head) and {"best_learned", "best_baseline", "ratio_within_1pct"} <= set(head)
    assert set(head["constrained"]) == {"t_first_feasible_s", "t_within_1pct_s", "gap_at_20ms", "gap_at_50ms"}
    assert head["best_learned"] in seeded and head["best_baseline"] in set(tp["arms"]) - seeded
    md = (proj / "reports/report.md").read_text()
    assert "## Table 3: time to solution" in md and "(../plots/time_to_solution/tabletop.png)" in md
    assert (proj / "plots/time_to_solution/tabletop.png").stat().st_size > 0


def yaml_params(proj) -> dict:
    import yaml

    return yaml.safe_load((proj / "params.yaml").read_text())


def _uniform_parts(problem, *, steps: int):
    """IPOPT defaults, uniform guesses in the problem's box and a projection of `steps` Adam steps."""
    return SolverSpec.for_problem(problem), UniformGuesses(problem.normaliser()), OnlineProjection(steps=steps)


def test_trajdiff_solve_and_table3_run_one_path(tabletop20):
    """solve_online (trajdiff solve) and run_table (Table 3) on the same instance, draw and solver: the same solves."""
    from trajdiff.evaluation.time_to_solution import draw_seed

    problem, ids, p = tabletop20
    spec, uniform, proj = _uniform_parts(problem, steps=50)
    arms = {"uniform_proj": ArmRun("uniform_proj", {0: uniform}, OnlineSampling(), proj, spec)}
    with SolverPool([spec]) as pool:
        ev = run_table(problem, pool, arms, ids[:1], p[:1], k=3, order_seed=0)
        online = solve_online(problem, p[0], model_path=uniform, n_samples=3, seed=draw_seed(0, 0, ids[0]),
                              projection=proj, pool=pool)  # fmt: skip
    assert online.n_converged == int(ev.success.sum()) and len(online.optima) >= 1
    table = np.unique(np.round(ev.objective.dropna().to_numpy(), 6))
    np.testing.assert_allclose(sorted(o.objective for o in online.optima), table, rtol=1e-5)


def test_a_rank_rule_solves_the_best_scored_of_more_candidates(tabletop20):
    """rank: draw 6, refine, solve the 2 lowest t_f + penalty * V (by hand from the same draw and refinement)."""
    from trajdiff.online.instance import OnlineRanking, draw_candidates, rank_candidates, refine, run_instance

    problem, _, p = tabletop20
    spec, uniform, proj = _uniform_parts(problem, steps=5)
    x, norm, _ = draw_candidates(problem, p[0], uniform, 6, 7, OnlineSampling())
    refined = refine(problem, norm, p[0], x, proj)
    score = refined.x[:, 0] + 10.0 * refined.violation
    rank = OnlineRanking(draw=6, solve=2, penalty=10.0)
    assert list(rank_candidates(problem, p[0], refined.x, refined, rank)) == list(np.argsort(score)[:2])
    with SolverPool([spec]) as pool:
        run = run_instance(problem, p[0], uniform, k=4, seed=7, sampling=OnlineSampling(), projection=proj, pool=pool,
                           spec=spec, rank=rank)  # fmt: skip
    assert len(run.found) == 2
    np.testing.assert_array_equal(run.x, refined.x[np.argsort(score)[:2]])
    raw = rank_candidates(problem, p[0], x, None, OnlineRanking(6, 3, 0.0))  # no refinement: t_f alone at penalty 0
    assert list(raw) == list(np.argsort(x[:, 0], kind="stable")[:3])


def test_rank_rules_are_checked_and_reach_the_arm(tabletop20):
    from trajdiff.evaluation.time_to_solution import prepare_arms
    from trajdiff.infra.config import ParamsError, render_profile, validate

    raw = render_profile("default")
    raw["time_to_solution"]["tabletop"]["rank"] = {"uniform": {"draw": 3, "solve": 2, "penalty": 1.0}}
    problem, spec = tabletop20[0], SolverSpec.for_problem(tabletop20[0])
    arms = ["uniform", "uniform_proj"]
    solvers = {a: ("ipopt", spec) for a in arms}
    ready = prepare_arms(
        problem, validate(raw), arms, solvers, norm=problem.normaliser(), index=None, model_dir=None, k=2
    )
    assert (ready["uniform"].rank.draw, ready["uniform"].rank.solve) == (3, 2) and ready["uniform_proj"].rank is None
    raw["time_to_solution"]["tabletop"]["rank"] = {"uniform": {"draw": 1, "solve": 2, "penalty": 1.0}}
    with pytest.raises(ParamsError, match=r"time_to_solution.tabletop.rank.uniform: solve=2 exceeds draw=1"):
        validate(raw)
    raw["time_to_solution"]["tabletop"]["rank"] = {"snopt": {"draw": 2, "solve": 1, "penalty": 1.0}}
    with pytest.raises(ParamsError, match=r"time_to_solution.tabletop.rank: 'snopt' is not a registered arm"):
        validate(raw)


def test_table3_samples_with_its_own_sampler_and_refuses_guided_arms_without_ddpm(tabletop20):
    from trajdiff.evaluation.time_to_solution import prepare_arms
    from trajdiff.infra.config import ParamsError, render_profile, validate

    raw = render_profile("default")
    raw["time_to_solution"]["tabletop"].update(sampler="dpmpp2m", steps=7, arms=["uniform", "uniform_proj"])
    params = validate(raw)
    problem = tabletop20[0]
    spec = SolverSpec.for_problem(problem)
    ready = prepare_arms(
        problem,
        params,
        ["uniform"],
        {"uniform": ("ipopt", spec)},
        norm=problem.normaliser(),
        index=None,
        model_dir=None,  # no model arm: nothing is loaded
        k=2,
    )
    assert (ready["uniform"].sampling.sampler, ready["uniform"].sampling.ddim_steps) == ("dpmpp2m", 7)
    raw["time_to_solution"]["tabletop"].update(arms=["constrained_guided"])
    with pytest.raises(ParamsError, match=r"time_to_solution.tabletop: the guided arms \['constrained_guided'\]"):
        validate(raw)
    raw["time_to_solution"]["tabletop"].update(sampler="ddpm")
    validate(raw)  # the guided arms sample with DDPM
