"""Terminal projection: lowers V, stays in the box, leaves feasible samples and steps=0 untouched."""

import numpy as np
import pyarrow as pa
import pytest
import torch

from trajdiff.dataset.generate import load_split, normalisation_from
from trajdiff.modeling.sampler import samples_table
from trajdiff.online.projection import STALL_KEYWORDS, AdamConstants, project, project_table
from trajdiff.problems import get_problem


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


@pytest.mark.parametrize("steps", [0, 1, 300])
def test_feasible_samples_stay_bit_identical_in_mixed_batches_and_in_the_stage_table(steps, small_data):
    """Feasible samples interleaved with infeasible guesses, batches of 3: any steps leave them (and steps=0 all)."""
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    x, p, _ = load_split(problem, small_data["tabletop"], "train")
    with torch.no_grad():
        ok = problem.violation(torch.as_tensor(x), torch.as_tensor(p)).numpy() < 1e-4  # below stop_below
    n = int(ok.sum())
    assert n >= 2
    xm, pm = np.empty((2 * n, problem.x_dim)), np.repeat(p[ok], 2, 0)
    xm[0::2] = x[ok]
    xm[1::2] = norm.x_from_unit(np.random.default_rng(2).uniform(-1, 1, size=(n, problem.x_dim)))
    res = project(problem, norm, xm, pm, steps=steps, lr=0.03, batch_size=3)
    kept = np.arange(2 * n) if steps == 0 else np.arange(0, 2 * n, 2)
    assert np.array_equal(res.x[kept], xm[kept]) and (res.steps_taken[kept] == 0).all()
    if steps:
        assert (res.steps_taken[1::2] > 0).all() and not np.array_equal(res.x[1::2], xm[1::2])
    # The project stage's samples table (samples_table of the projected x): the same rows as the raw samples'.
    ids = np.arange(2 * n)
    table = samples_table(problem, res.x, pm, ids, n_samples=1, method="m_proj", model_seed=0)
    raw = samples_table(problem, xm, pm, ids, n_samples=1, method="m_proj", model_seed=0)
    assert table.take(kept).equals(raw.take(kept))


def _adam_one_at_a_time(problem, norm, x, p, *, steps, lr, stop_below):
    """Reference: each sample alone with torch.optim.Adam, clipped to the box, stopped once V < stop_below."""
    z_lo, z_hi = (torch.as_tensor(b) for b in norm.unit_bounds())
    out, taken = [], []
    for xi, pi in zip(torch.as_tensor(x), torch.as_tensor(p)):
        z = torch.clamp(norm.x_to_unit(xi[None]), z_lo, z_hi).requires_grad_(True)
        opt, k = torch.optim.Adam([z], lr=lr), 0
        for _ in range(steps):
            opt.zero_grad()
            v = problem.violation(norm.x_from_unit(z), pi[None]).sum()
            if v.item() < stop_below:
                break
            v.backward()
            opt.step()
            k += 1
            with torch.no_grad():
                z.clamp_(z_lo, z_hi)
        out.append(xi.numpy() if k == 0 else norm.x_from_unit(z.detach())[0].numpy())
        taken.append(k)
    return np.stack(out), np.array(taken)


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_the_compacted_batch_matches_adam_run_on_each_sample_alone(name, small_data):
    """The batch drops samples as they stop; each one's path is that of torch.optim.Adam on it alone."""
    problem = get_problem(name)
    norm = normalisation_from(problem, small_data[name])
    x, p, _ = load_split(problem, small_data[name], "train")
    rng = np.random.default_rng(3)
    # Optima with a little noise stop at different steps; two untouched optima stop at step 0.
    z = np.clip(norm.x_to_unit(x[:10]) + rng.normal(0, 0.05, size=(10, problem.x_dim)), -1, 1)
    xs = np.concatenate([norm.x_from_unit(z), x[10:12]])
    ps = p[:12]
    res = project(problem, norm, xs, ps, steps=60, lr=0.01, batch_size=5)
    ref_x, ref_taken = _adam_one_at_a_time(problem, norm, xs, ps, steps=60, lr=0.01, stop_below=1e-4)
    np.testing.assert_array_equal(res.steps_taken, ref_taken)
    assert len(set(ref_taken.tolist())) >= 3  # samples stopped at different steps: the compaction was exercised
    np.testing.assert_allclose(res.x, ref_x, rtol=1e-9, atol=1e-11)


def _uniform_arm(problem, norm, p, *, seeds, rng) -> pa.Table:
    """Uniform guesses for 3 problems x 2 samples per model seed, one block per seed, as the uniform arm has."""
    ids = np.arange(3)
    return pa.concat_tables(
        [
            samples_table(
                problem,
                norm.x_from_unit(rng.uniform(-1, 1, size=(6, problem.x_dim))),
                p[:3],
                ids,
                n_samples=2,
                method="uniform",
                model_seed=seed,
            )
            for seed in seeds
        ]
    )


def _project_uniform_arm(problem, norm, raw, p, **options):
    """project_table of _uniform_arm's table, the raw sampling timed at 10 ms per sample."""
    ids = np.arange(3)
    return project_table(
        problem, norm, raw, dict(zip(ids, p[:3])), {"sample_time_per_sample_s": 0.01}, arm="uniform_proj", **options
    )


def test_project_table_is_project_on_each_seed_block_with_its_costs(small_data):
    """The sample stage's projected arm: rows in the raw table's order, x = project(x), raw V kept, the costs."""
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    _, p, _ = load_split(problem, small_data["tabletop"], "train")
    raw = _uniform_arm(problem, norm, p, seeds=(0, 1), rng=np.random.default_rng(2))
    table, metrics = _project_uniform_arm(problem, norm, raw, p, steps=40, lr=0.03)
    x0 = np.stack(raw.column("x").to_pylist())
    ref = project(problem, norm, x0, np.repeat(p[:3], 2, 0)[np.tile(np.arange(6), 2)], steps=40, lr=0.03)
    assert table.column("method").to_pylist() == ["uniform_proj"] * 12
    assert table.column("model_seed").to_pylist() == raw.column("model_seed").to_pylist()
    assert table.column("problem_id").to_pylist() == raw.column("problem_id").to_pylist()
    np.testing.assert_allclose(np.stack(table.column("x").to_pylist()), ref.x, rtol=0, atol=1e-12)
    assert table.column("raw_violation").to_pylist() == raw.column("violation").to_pylist()
    assert table.column("projection_steps").to_pylist() == ref.steps_taken.tolist()
    assert metrics["n"] == 12 and metrics["feasible_permille_raw"] == 0.0
    assert metrics["feasible_permille"] == pytest.approx((ref.violation < 1e-3).mean() * 1000)
    per = metrics["projection_time_per_sample_s"]
    assert metrics["sample_time_per_sample_s"] == pytest.approx(0.01 + per)
    assert metrics["extra_time_per_sample_s"] == per and metrics["extra_cost_ratio"] == pytest.approx(per / 0.01)


def _infeasible_guesses(problem, norm, p, n, seed):
    rng = np.random.default_rng(seed)
    return norm.x_from_unit(rng.uniform(-1, 1, size=(n, problem.x_dim))), p[rng.integers(len(p), size=n)]


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_fp32_steps_lower_v_stay_in_the_box_and_report_float64_v_of_the_result(name, small_data):
    problem = get_problem(name)
    norm = normalisation_from(problem, small_data[name])
    _, p, _ = load_split(problem, small_data[name], "train")
    x0, pp = _infeasible_guesses(problem, norm, p, 16, 4)
    with torch.no_grad():
        v0 = problem.violation(torch.as_tensor(x0), torch.as_tensor(pp)).numpy()
    res = project(problem, norm, x0, pp, steps=200, lr=0.02, precision="fp32")
    ref = project(problem, norm, x0, pp, steps=200, lr=0.02)
    assert res.x.dtype == np.float64 and res.violation.dtype == np.float64
    z = norm.x_to_unit(res.x)
    assert (z >= -1 - 1e-6).all() and (z <= 1 + 1e-6).all()  # clipped in float32, mapped back in float64
    assert (res.violation <= v0).all() and np.median(res.violation / v0) < 0.2
    with torch.no_grad():  # V of the returned x, in float64 with the float64 parameters
        np.testing.assert_allclose(
            problem.violation(torch.as_tensor(res.x), torch.as_tensor(pp)).numpy(), res.violation, rtol=1e-12
        )
    # the same Adam path to float32 rounding for the first steps: after 5 steps, within 1e-4 of fp64's
    short32 = project(problem, norm, x0, pp, steps=5, lr=0.02, precision="fp32")
    short64 = project(problem, norm, x0, pp, steps=5, lr=0.02)
    np.testing.assert_allclose(norm.x_to_unit(short32.x), norm.x_to_unit(short64.x), atol=1e-4)
    assert not np.array_equal(short32.x, short64.x)  # fp32 really ran: float32 rounding shows in the result
    assert np.median(res.violation) < 2 * np.median(ref.violation) + 1e-3


def test_a_stalled_sample_stops_at_a_multiple_of_the_window_and_a_long_window_changes_nothing(small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    _, p, _ = load_split(problem, small_data["tabletop"], "train")
    x0, pp = _infeasible_guesses(problem, norm, p, 12, 5)
    plain = project(problem, norm, x0, pp, steps=40, lr=0.03)
    # W = 5 and a ratio no Adam path meets (V / 1e9 in 5 steps): every infeasible sample stops at step 5
    stalled = project(problem, norm, x0, pp, steps=40, lr=0.03, stall_window=5, stall_ratio=1e-9)
    assert (stalled.steps_taken == 5).all()
    np.testing.assert_array_equal(stalled.x, project(problem, norm, x0, pp, steps=5, lr=0.03).x)
    # a window longer than the steps never checks: bit for bit the plain projection
    long = project(problem, norm, x0, pp, steps=40, lr=0.03, stall_window=41, stall_ratio=1e-9)
    assert np.array_equal(long.x, plain.x) and np.array_equal(long.steps_taken, plain.steps_taken)
    # a mix of stall stops and feasibility stops: the compacted batch stops each row where it stops alone
    mixed = dict(steps=60, lr=0.03, stall_window=10, stall_ratio=0.7)
    batch, alone = project(problem, norm, x0, pp, **mixed), project(problem, norm, x0, pp, batch_size=1, **mixed)
    np.testing.assert_array_equal(batch.steps_taken, alone.steps_taken)
    np.testing.assert_allclose(batch.x, alone.x, rtol=0, atol=1e-12)
    stalled_rows = (batch.violation >= 1e-4) & (batch.steps_taken < 60)
    assert stalled_rows.any() and (batch.steps_taken[stalled_rows] % 10 == 0).all()


def test_the_params_options_are_project_keywords_and_reach_it_through_project_table(small_data):
    import inspect

    from trajdiff.infra.config import ProjectionParams

    cfg = ProjectionParams(steps=20, lr=0.03, batch_size=64, precision="fp32", per_problem={})
    assert set(cfg.options()) <= set(inspect.signature(project).parameters) | set(STALL_KEYWORDS)
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    _, p, _ = load_split(problem, small_data["tabletop"], "train")
    raw = _uniform_arm(problem, norm, p, seeds=(0,), rng=np.random.default_rng(7))
    table, _ = _project_uniform_arm(problem, norm, raw, p, **cfg.options())
    ref = project(problem, norm, np.stack(raw.column("x").to_pylist()), np.repeat(p[:3], 2, 0), **cfg.options())
    np.testing.assert_array_equal(np.stack(table.column("x").to_pylist()), ref.x)


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"precision": "fp16"}, "precision must be one of"),
        ({"stall_window": -1}, "stall_window must be >= 0"),
        ({"stall_ratio": 0.0}, "stall_ratio in"),
        ({"stall_ratio": 1.5}, "stall_ratio in"),
        ({"engine": "numpy"}, "engine must be one of"),
        ({"engine": "casadi", "precision": "fp32"}, "casadi: fp64 only"),
    ],
)
def test_bad_projection_options_are_refused_by_name(bad, match, small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    _, p, _ = load_split(problem, small_data["tabletop"], "train")
    x0, pp = _infeasible_guesses(problem, norm, p, 2, 6)
    with pytest.raises(ValueError, match=match):
        project(problem, norm, x0, pp, steps=3, **bad)


def test_adam_constants_are_the_old_betas_and_eps_keywords():
    problem = get_problem("tabletop")
    norm = problem.normaliser()
    _, p = problem.sample_instances(2, 3)
    x = problem.random_guesses(np.random.default_rng(1), 4)
    pp = np.repeat(p, 2, 0)
    kw = dict(steps=15, lr=0.05)
    old = project(problem, norm, x, pp, betas=(0.8, 0.99), eps=1e-6, **kw)
    new = project(problem, norm, x, pp, adam=AdamConstants((0.8, 0.99), 1e-6), **kw)
    assert np.array_equal(old.x, new.x) and np.array_equal(old.steps_taken, new.steps_taken)
    assert not np.array_equal(project(problem, norm, x, pp, **kw).x, old.x)
    with pytest.raises(TypeError, match="unexpected keyword argument 'beta'"):
        project(problem, norm, x, pp, beta=(0.9, 0.9))


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
@pytest.mark.parametrize("steps, window", [(300, 0), (37, 0), (120, 10)])  # a partial last chunk; the stall stop
def test_the_casadi_engine_follows_the_torch_fp64_path_row_by_row(name, steps, window, small_data):
    """engine="casadi" (CasADi's V, float64, frozen rows instead of compaction) takes the torch fp64 path: the same
    steps per sample, x within 1e-9, untouched samples bit for bit."""
    problem = get_problem(name)
    norm = normalisation_from(problem, small_data[name])
    x, p, _ = load_split(problem, small_data[name], "train")
    rng = np.random.default_rng(5)
    noisy = norm.x_from_unit(np.clip(norm.x_to_unit(x[:4]) + rng.normal(0, 0.05, (4, problem.x_dim)), -1, 1))
    guesses = norm.x_from_unit(rng.uniform(-1, 1, size=(3, problem.x_dim)))
    with torch.no_grad():
        ok = np.flatnonzero(problem.violation(torch.as_tensor(x), torch.as_tensor(p)).numpy() < 1e-5)[:2]
    xs, ps = np.concatenate([noisy, guesses, x[ok]]), np.concatenate([p[:7], p[ok]])  # the last two: feasible
    kw = dict(steps=steps, lr=0.03, precision="fp64", stall_window=window, betas=(0.85, 0.995))
    ref = project(problem, norm, xs, ps, **kw)
    got = project(problem, norm, xs, ps, engine="casadi", **kw)
    np.testing.assert_array_equal(got.steps_taken, ref.steps_taken)
    assert len(set(ref.steps_taken.tolist())) >= 3 and ref.steps_taken[-2:].tolist() == [0, 0]
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(got.violation, ref.violation, rtol=1e-8, atol=1e-12)
    assert np.array_equal(got.x[-2:], xs[-2:])


@pytest.mark.parametrize(
    "name, taken, row_sums",
    [  # torch's fp64 projection of these 4 guesses when the casadi engine was added (2026-12-25), 300 steps, lr 0.03
        (
            "tabletop",
            [215, 239, 244, 190],
            [-110.90667851741628, -110.81259017762689, -111.32018401481093, -110.90766385012931],
        ),  # fmt: skip
        ("twocar", [91, 98, 70, 91], [5.979391668915176, 9.345038343194213, 12.593619711904136, 7.799264098373423]),
    ],
)
def test_golden_per_instance_projection_of_four_uniform_guesses(name, taken, row_sums):
    """The per-instance path's projection (OnlineProjection fp64 -> engine casadi) of k = 4 fixed guesses: every
    sample feasible, after the recorded steps, at the recorded x (row sums within 1e-9)."""
    from trajdiff.online.instance import OnlineProjection, refine

    problem, norm = get_problem(name), get_problem(name).normaliser()
    _, p = problem.sample_instances(1, 2026)
    x = problem.random_guesses(np.random.default_rng(7), 4)
    res = refine(problem, norm, p[0], x, OnlineProjection(steps=300, lr=0.03, precision="fp64"))
    assert res.steps_taken.tolist() == taken and (res.violation == 0).all()
    np.testing.assert_allclose(res.x.sum(1), row_sums, rtol=0, atol=1e-9)
    fp32 = refine(problem, norm, p[0], x, OnlineProjection(steps=300, lr=0.03, precision="fp32"))  # torch's
    ref32 = project(problem, norm, x, np.repeat(p, 4, 0), steps=300, lr=0.03, precision="fp32")
    assert np.array_equal(fp32.x, ref32.x)
