"""Table 1 / Table 2 statistics and the paired problem bootstrap against hand-computed values."""
import json

import numpy as np
import pandas as pd
import pytest

from trajdiff.evaluate import (_weighted_q, ci_excludes_zero, paired_bootstrap, table1, table1_frame, table2,
                               time_bootstraps, violation_stats)

V0 = [0.0, 0.0005, 0.002, 1.0, 3.0]
V1 = [0.0, 0.0, 2.0, 4.0, 4.0]


def _samples(method, seed, v, problem_ids=None):
    v = np.asarray(v, float)
    pid = np.arange(len(v)) if problem_ids is None else np.asarray(problem_ids)
    return pd.DataFrame({"problem_id": pid, "method": method, "model_seed": seed, "sample_idx": 0,
                         "violation": v, "v_goal": 0.25 * v, "v_obstacle": 0.75 * v})


def test_violation_stats_by_hand():
    s = violation_stats(np.array(V0))
    # mean 4.0025 / 5; squared deviations sum to 6.79600275, / 4, sqrt
    assert s["n"] == 5
    assert s["mean"] == pytest.approx(0.8005)
    assert s["std"] == pytest.approx(np.sqrt(6.79600275 / 4))
    assert s["std"] == pytest.approx(1.3034572298, rel=1e-9)
    assert s["q25"] == pytest.approx(0.0005)      # h = 4 * 0.25 = 1 -> the second value
    assert s["median"] == pytest.approx(0.002)
    assert s["feasible_permille"] == pytest.approx(400.0)  # 0 and 0.0005 are < 1e-3


def test_violation_stats_degenerate_is_json_safe():
    assert violation_stats(np.array([2.0]))["std"] is None
    empty = violation_stats(np.array([]))
    assert empty["n"] == 0 and empty["mean"] is None and empty["feasible_permille"] is None
    nan = violation_stats(np.array([np.nan, 0.0]))
    assert nan["feasible_permille"] == 500.0 and nan["mean"] == 0.0  # NaN: infeasible, out of the moments
    json.dumps([empty, nan], allow_nan=False)


def test_table1_pooled_per_seed_spread_terms():
    df = pd.concat([_samples("vanilla", 0, V0), _samples("vanilla", 1, V1), _samples("uniform", 0, [5.0, 6.0]),
                    _samples("constrained", 0, V0), _samples("constrained", 1, V0)])
    t1 = table1(df)
    assert list(t1) == ["constrained", "vanilla", "uniform"]
    van = t1["vanilla"]
    # pooled, sorted: 0 0 0 .0005 .002 1 2 3 4 4 -> q25 at h = 2.25: 0 + 0.25 * 0.0005; median at 4.5
    assert van["pooled"]["n"] == 10
    assert van["pooled"]["mean"] == pytest.approx(1.40025)
    assert van["pooled"]["q25"] == pytest.approx(0.000125)
    assert van["pooled"]["median"] == pytest.approx(0.501)
    assert van["pooled"]["feasible_permille"] == pytest.approx(400.0)
    assert van["per_seed"]["0"]["mean"] == pytest.approx(0.8005)
    # seed 1: deviations -2 -2 0 2 2 -> std sqrt(16 / 4) = 2; q25 at h = 1 -> 0
    assert van["per_seed"]["1"] == pytest.approx({"n": 5, "mean": 2.0, "std": 2.0, "q25": 0.0,
                                                  "median": 2.0, "feasible_permille": 400.0})
    # std (ddof 1) of two values = |a - b| / sqrt(2)
    assert van["seed_spread"]["mean"] == pytest.approx(1.1995 / np.sqrt(2))
    assert van["seed_spread"]["q25"] == pytest.approx(0.0005 / np.sqrt(2))
    assert van["seed_spread"]["feasible_permille"] == pytest.approx(0.0)
    assert van["terms"] == pytest.approx({"goal": 0.25 * 1.40025, "obstacle": 0.75 * 1.40025})
    assert t1["constrained"]["seed_spread"] == pytest.approx({"mean": 0.0, "q25": 0.0, "feasible_permille": 0.0})
    assert t1["uniform"]["seed_spread"] is None
    json.dumps(t1, allow_nan=False)
    frame = table1_frame(t1)
    assert frame.method.tolist() == ["constrained", "vanilla", "uniform"]
    assert frame.set_index("method").loc["vanilla", "q25"] == pytest.approx(0.000125)


def _two_methods(rng, n_problems=30, n=12):
    pid = np.repeat(np.arange(n_problems), n)
    good = rng.exponential(0.01, len(pid)) * (rng.random(len(pid)) < 0.5)
    bad = 0.5 + rng.exponential(1.0, len(pid))
    return pd.concat([_samples("constrained", 0, good, pid), _samples("vanilla", 0, bad, pid)], ignore_index=True)


def test_paired_bootstrap_clear_winner_excludes_zero():
    df = _two_methods(np.random.default_rng(1))
    q = paired_bootstrap(df, stat="q25", n_boot=300, seed=0)
    t1 = table1(df)
    assert q["estimate"] == pytest.approx(t1["constrained"]["pooled"]["q25"] - t1["vanilla"]["pooled"]["q25"])
    assert q["hi"] < 0 and ci_excludes_zero(q) and q["p_a_better"] == 1.0 and q["n_problems"] == 30
    f = paired_bootstrap(df, stat="feasible_permille", n_boot=300, seed=0)
    assert f["estimate"] == pytest.approx(t1["constrained"]["pooled"]["feasible_permille"])  # vanilla has none
    assert f["lo"] > 0 and f["p_a_better"] == 1.0
    assert paired_bootstrap(df, stat="q25", n_boot=300, seed=0) == q   # seeded: reproducible


def test_paired_bootstrap_identical_methods_gives_zero():
    df = _two_methods(np.random.default_rng(2))
    same = pd.concat([df[df.method == "constrained"], df[df.method == "constrained"].assign(method="vanilla")])
    for stat in ("q25", "feasible_permille"):
        b = paired_bootstrap(same, stat=stat, n_boot=200, seed=3)
        assert b["estimate"] == 0 and b["lo"] == 0 and b["hi"] == 0 and not ci_excludes_zero(b)
    with pytest.raises(ValueError):
        paired_bootstrap(df, stat="mean", n_boot=20)


def test_weighted_quantile_equals_quantile_of_resampled_pool():
    rng = np.random.default_rng(4)
    sizes = np.array([3, 1, 5, 2])                       # unequal samples per problem
    owner = np.repeat(np.arange(4), sizes)
    v = rng.normal(size=len(owner))
    order = np.argsort(v)
    counts = rng.multinomial(4, [0.25] * 4, size=20)
    got = _weighted_q(v[order], owner[order], counts, 0.25)
    want = [np.quantile(np.concatenate([v[owner == j] for j in np.repeat(np.arange(4), c)]), 0.25) for c in counts]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def _warm():
    rows = [  # method, converged, total, wall, iterations, rel_objective
        ("constrained", True, 1.0, 0.5, 10, 0.0), ("constrained", True, 2.0, 1.5, 20, 0.0005),
        ("constrained", True, 3.0, 2.5, 30, 0.1), ("constrained", False, 100.0, 99.0, 999, np.nan),
        ("uniform", False, 50.0, 50.0, 500, np.nan), ("uniform", False, 60.0, 60.0, 500, np.nan),
    ]
    df = pd.DataFrame(rows, columns=["method", "converged", "total_time_s", "solve_wall_s", "iterations", "rel_objective"])
    return df.assign(problem_id=[0, 1, 0, 1, 0, 1], model_seed=0, sample_idx=0, status="x", sample_time_s=0.0,
                     solve_cpu_s=df.solve_wall_s, objective=1.0, violation=0.0, best_known=1.0)


def test_table2_by_hand():
    t2 = table2(_warm())
    c = t2["constrained"]
    assert c["n"] == 4 and c["n_converged"] == 3
    assert c["converged_rate"] == pytest.approx(0.75)   # the failed run stays in the denominator ...
    assert c["time_mean"] == pytest.approx(2.0)         # ... but not in the time statistics
    assert c["time_std"] == pytest.approx(1.0)
    assert c["time_q25"] == pytest.approx(1.5)
    assert c["time_median"] == pytest.approx(2.0)
    assert c["solve_median"] == pytest.approx(1.5)
    assert c["iterations_mean"] == pytest.approx(20.0) and c["iterations_median"] == pytest.approx(20.0)
    assert c["rel_objective_median"] == pytest.approx(0.0005)
    assert c["rel_objective_mean"] == pytest.approx(0.1005 / 3)
    assert c["best_known_rate"] == pytest.approx(2 / 3)
    u = t2["uniform"]
    assert u["n"] == 2 and u["n_converged"] == 0 and u["converged_rate"] == 0.0
    assert u["time_median"] is None and u["time_std"] is None
    json.dumps(t2, allow_nan=False)


def test_time_bootstraps_only_present_pairs():
    warm = _warm()
    tb = time_bootstraps(warm, n_boot=50, seed=0)
    assert tb == {}                                     # uniform never converged, vanilla absent
    warm = pd.concat([warm, warm[warm.method == "constrained"].assign(method="vanilla", total_time_s=lambda d: d.total_time_s * 2)])
    tb = time_bootstraps(warm, n_boot=50, seed=0)
    assert list(tb) == ["constrained_vs_vanilla"]
    assert tb["constrained_vs_vanilla"]["estimate"] == pytest.approx(2.0 - 4.0)
