"""Table 1 / Table 2 statistics and the paired problem bootstrap against hand-computed values."""

import json

import numpy as np
import pandas as pd
import pytest

from trajdiff.evaluation.bootstrap import _stat_fn, _weighted_q, ci_excludes_zero, paired_bootstrap, seed_pair_wins
from trajdiff.evaluation.paper_tables import (
    candidate_batches,
    table1,
    table1_frame,
    table2,
    time_bootstraps,
    trained_comparisons,
    violation_stats,
)

V0 = [0.0, 0.0005, 0.002, 1.0, 3.0]
V1 = [0.0, 0.0, 2.0, 4.0, 4.0]


def _samples(method, seed, v, problem_ids=None):
    v = np.asarray(v, float)
    pid = np.arange(len(v)) if problem_ids is None else np.asarray(problem_ids)
    return pd.DataFrame(
        {
            "problem_id": pid,
            "method": method,
            "model_seed": seed,
            "sample_idx": 0,
            "violation": v,
            "v_goal": 0.25 * v,
            "v_obstacle": 0.75 * v,
        }
    )


def test_violation_stats_by_hand():
    s = violation_stats(np.array(V0))
    # mean 4.0025 / 5; squared deviations sum to 6.79600275, / 4, sqrt
    assert s["n"] == 5
    assert s["mean"] == pytest.approx(0.8005)
    assert s["std"] == pytest.approx(np.sqrt(6.79600275 / 4))
    assert s["std"] == pytest.approx(1.3034572298, rel=1e-9)
    assert s["q25"] == pytest.approx(0.0005)  # h = 4 * 0.25 = 1 -> the second value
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
    df = pd.concat(
        [
            _samples("vanilla", 0, V0),
            _samples("vanilla", 1, V1),
            _samples("uniform", 0, [5.0, 6.0]),
            _samples("constrained", 0, V0),
            _samples("constrained", 1, V0),
        ]
    )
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
    assert van["per_seed"]["1"] == pytest.approx(
        {"n": 5, "mean": 2.0, "std": 2.0, "q25": 0.0, "median": 2.0, "feasible_permille": 400.0}
    )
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
    assert paired_bootstrap(df, stat="q25", n_boot=300, seed=0) == q  # seeded: reproducible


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
    sizes = np.array([3, 1, 5, 2])  # unequal samples per problem
    owner = np.repeat(np.arange(4), sizes)
    v = rng.normal(size=len(owner))
    order = np.argsort(v)
    counts = rng.multinomial(4, [0.25] * 4, size=20)
    got = _weighted_q(v[order], counts[:, owner[order]], 0.25)
    want = [np.quantile(np.concatenate([v[owner == j] for j in np.repeat(np.arange(4), c)]), 0.25) for c in counts]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def _warm():
    rows = [  # method, converged, total, wall, iterations, rel_objective
        ("constrained", True, 1.0, 0.5, 10, 0.0),
        ("constrained", True, 2.0, 1.5, 20, 0.0005),
        ("constrained", True, 3.0, 2.5, 30, 0.1),
        ("constrained", False, 100.0, 99.0, 999, np.nan),
        ("uniform", False, 50.0, 50.0, 500, np.nan),
        ("uniform", False, 60.0, 60.0, 500, np.nan),
    ]
    df = pd.DataFrame(
        rows, columns=["method", "converged", "total_time_s", "solve_wall_s", "iterations", "rel_objective"]
    )
    return df.assign(
        problem_id=[0, 1, 0, 1, 0, 1],
        model_seed=0,
        sample_idx=0,
        status="x",
        sample_time_s=0.0,
        solve_cpu_s=df.solve_wall_s,
        objective=1.0,
        violation=0.0,
        best_known=1.0,
    )


def test_table2_by_hand():
    t2 = table2(_warm())
    c = t2["constrained"]
    assert c["n"] == 4 and c["n_converged"] == 3
    assert c["converged_rate"] == pytest.approx(0.75)  # the failed run stays in the denominator ...
    assert c["time_mean"] == pytest.approx(2.0)  # ... but not in the time statistics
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
    assert tb == {}  # uniform never converged, vanilla absent
    warm = pd.concat(
        [warm, warm[warm.method == "constrained"].assign(method="vanilla", total_time_s=lambda d: d.total_time_s * 2)]
    )
    tb = time_bootstraps(warm, n_boot=50, seed=0)
    assert list(tb) == ["constrained_vs_vanilla"]
    assert tb["constrained_vs_vanilla"]["estimate"] == pytest.approx(2.0 - 4.0)


def _seeded(rng, n_seeds=3, n_problems=8, n=3):
    """Two methods x n_seeds model seeds x problems x n samples, each seed with its own offset."""
    rows = []
    for method, level in (("constrained", 0.3), ("vanilla", 1.0)):
        for s in range(n_seeds):
            off = rng.normal(0, 0.5)
            pid = np.repeat(np.arange(n_problems), n)
            v = np.exp(rng.normal(np.log(level) + off, 1.0, len(pid))) * (rng.random(len(pid)) > 0.3) * 1e-2
            rows.append(_samples(method, s, v, pid))
    return pd.concat(rows, ignore_index=True)


@pytest.mark.parametrize("stat", ["q25", "median", "feasible_permille"])
def test_two_level_pool_weights_equal_the_explicitly_built_pool(stat):
    rng = np.random.default_rng(7)
    df = _seeded(rng)
    g = df[df.method == "vanilla"]
    problems = np.sort(g.problem_id.unique())
    fn, seeds = _stat_fn(g, problems, stat, "violation")
    assert seeds.tolist() == [0, 1, 2]
    cs, cp = rng.multinomial(3, [1 / 3] * 3, size=6), rng.multinomial(8, [1 / 8] * 8, size=6)
    got = fn(cs, cp)
    for b in range(6):
        pool = np.concatenate(
            [
                g.violation[(g.model_seed == s) & (g.problem_id == p)].to_numpy()
                for si, s in enumerate(seeds)
                for _ in range(cs[b, si])
                for pi, p in enumerate(problems)
                for _ in range(cp[b, pi])
            ]
        )
        want = (
            1000 * (pool < 1e-3).mean()
            if stat == "feasible_permille"
            else np.quantile(pool, {"q25": 0.25, "median": 0.5}[stat])
        )
        assert got[b] == pytest.approx(want, abs=1e-12)


def test_two_level_bootstrap_is_wider_and_problem_only_keeps_its_label():
    df = _seeded(np.random.default_rng(3), n_seeds=3, n_problems=40)
    two = paired_bootstrap(df, stat="q25", n_boot=400, seed=0)
    given = paired_bootstrap(df, stat="q25", n_boot=400, seed=0, resample_seeds=False)
    assert two["estimate"] == given["estimate"]  # the same data, the same point estimate
    assert two["resampled"] == "seeds+problems" and given["resampled"] == "problems"
    assert two["n_seeds_a"] == two["n_seeds_b"] == 3
    assert two["hi"] - two["lo"] > given["hi"] - given["lo"]


def test_seed_pair_wins_by_hand():
    # q25 (h = 3 * 0.25 = 0.75): constrained seeds 0.75 and 10.75; vanilla 5.75 and 0 + 0.75 * 0.25 = 0.1875
    df = pd.concat(
        [
            _samples("constrained", 0, [0, 1, 2, 3], [0, 0, 1, 1]),
            _samples("constrained", 1, [10, 11, 12, 13], [0, 0, 1, 1]),
            _samples("vanilla", 4, [5, 6, 7, 8], [0, 0, 1, 1]),
            _samples("vanilla", 5, [0, 0.25, 0.5, 1], [0, 0, 1, 1]),
        ]
    )
    w = seed_pair_wins(df, stat="q25")
    assert w["pairs"] == 4 and w["wins"] == 1 and w["ties"] == 0  # only (0 vs 4): 0.75 < 5.75
    assert w["per_pair"] == [[0, 4, -5.0], [0, 5, 0.5625], [1, 4, 5.0], [1, 5, 10.5625]]


def test_trained_comparisons_cover_the_other_trained_arms_by_hand():
    # the x0 arm is compared with uniform, vanilla and constrained; only the trained two count, and the paper's
    # pair is left to table1.json's "bootstrap". q25 (h = 0.75): x0 seed 0 [0, 1, 2, 3] -> 0.75; vanilla seed 4
    # [5, 6, 7, 8] -> 5.75; constrained seed 1 -> 10.75
    df = pd.concat(
        [
            _samples("constrained_x0", 0, [0, 1, 2, 3], [0, 0, 1, 1]),
            _samples("vanilla", 4, [5, 6, 7, 8], [0, 0, 1, 1]),
            _samples("constrained", 1, [10, 11, 12, 13], [0, 0, 1, 1]),
            _samples("uniform", 0, [20, 21, 22, 23], [0, 0, 1, 1]),  # not a trained arm: Table 1's baseline
        ]
    )
    out = trained_comparisons(df, n_boot=50, seed=0)
    assert sorted(out) == ["constrained_x0_vs_constrained", "constrained_x0_vs_vanilla"]
    x0_v = out["constrained_x0_vs_vanilla"]
    assert x0_v["q25"]["estimate"] == pytest.approx(0.75 - 5.75)
    assert x0_v["q25"]["a"] == "constrained_x0" and x0_v["q25"]["b"] == "vanilla"
    assert x0_v["q25"]["resampled"] == "seeds+problems"
    assert x0_v["feasible_permille"]["estimate"] == pytest.approx(250.0)  # one of x0's four is 0 < 1e-3
    assert x0_v["seed_pairs_q25"]["wins"] == 1 and x0_v["seed_pairs_q25"]["pairs"] == 1
    assert out["constrained_x0_vs_constrained"]["q25"]["estimate"] == pytest.approx(0.75 - 10.75)


def _simulate(rng, n_seeds, n_problems=60, n=4, tau=0.6, mu=(-1.0, -1.3)):
    """Probit model: feasible iff mu_arm + d_problem + u_seed + e > 0 with d, e ~ N(0, 1), u ~ N(0, tau^2).

    The population feasible ratio of an arm is Phi(mu / sqrt(2 + tau^2)) (d, u and e integrated out).
    """
    from scipy.stats import norm

    d = rng.normal(size=n_problems)
    rows = []
    for method, m in zip(("constrained", "vanilla"), mu):
        for s in range(n_seeds):
            u = rng.normal(0, tau)
            pid = np.repeat(np.arange(n_problems), n)
            feas = m + d[pid] + u + rng.normal(size=len(pid)) > 0
            rows.append(_samples(method, s, np.where(feas, 0.0, 1.0), pid))
    truth = 1000 * (norm.cdf(mu[0] / np.sqrt(2 + tau**2)) - norm.cdf(mu[1] / np.sqrt(2 + tau**2)))
    return pd.concat(rows, ignore_index=True), truth


def test_two_level_interval_covers_the_true_difference_and_the_problem_only_one_does_not():
    """Simulation with a known between-seed variance (fixed seed): coverage of the 95 % intervals."""
    rng = np.random.default_rng(2026)
    cover = {"seeds+problems": [], "problems": []}
    width = {"seeds+problems": [], "problems": []}
    for rep in range(150):
        df, truth = _simulate(rng, n_seeds=10)
        for resample in (True, False):
            b = paired_bootstrap(df, stat="feasible_permille", n_boot=300, seed=rep, resample_seeds=resample)
            cover[b["resampled"]].append(b["lo"] <= truth <= b["hi"])
            width[b["resampled"]].append(b["hi"] - b["lo"])
    two, given = np.mean(cover["seeds+problems"]), np.mean(cover["problems"])
    assert 0.86 <= two <= 0.99, two  # about 95 % (the percentile bootstrap of 10 seeds is a bit short)
    assert given < two - 0.15, (given, two)  # problem-only intervals ignore seed spread: they under-cover
    assert np.mean(width["seeds+problems"]) > 1.3 * np.mean(width["problems"])


def test_two_level_interval_tightens_with_more_seeds():
    rng = np.random.default_rng(11)
    widths = {}
    for n_seeds in (3, 12):
        w = []
        for rep in range(40):
            df, _ = _simulate(rng, n_seeds=n_seeds)
            b = paired_bootstrap(df, stat="feasible_permille", n_boot=300, seed=rep)
            w.append(b["hi"] - b["lo"])
        widths[n_seeds] = np.mean(w)
    assert widths[12] < 0.75 * widths[3], widths


def test_candidate_batches_by_hand():
    # one problem, one seed: three starts, sampled at 0.01 s each
    warm = pd.DataFrame(
        {
            "method": "constrained",
            "model_seed": 0,
            "problem_id": 7,
            "sample_idx": [0, 1, 2],
            "converged": [False, True, True],
            "solve_wall_s": [0.5, 0.3, 0.2],
            "objective": [np.nan, 2.2, 2.0],
            "best_known": 2.0,
            "sample_time_s": 0.01,
        }
    )
    c = candidate_batches(warm, ks=(1, 2, 3, 5))["constrained"]
    assert set(c) == {"1", "2", "3"}  # k = 5 > the 3 starts: skipped
    assert c["1"]["any_converged_rate"] == 0.0 and c["1"]["time_to_first_median"] is None
    assert c["2"]["time_to_first_median"] == pytest.approx(2 * 0.01 + 0.3)
    assert c["2"]["best_rel_objective_mean"] == pytest.approx(0.1) and c["2"]["at_best_rate"] == 0.0
    assert c["3"]["time_to_first_median"] == pytest.approx(3 * 0.01 + 0.2)
    assert c["3"]["best_rel_objective_mean"] == pytest.approx(0.0) and c["3"]["at_best_rate"] == 1.0


def test_missing_sample_files_are_named(tmp_path):
    from trajdiff.evaluation.paper_tables import load_samples
    from trajdiff.infra.io import DataError

    with pytest.raises(DataError, match=r"missing sample files: \[.*constrained-0.parquet.*uniform.parquet"):
        load_samples(tmp_path, [0])


def test_a_corrupt_sample_file_is_named_and_the_x_column_is_left_out(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from trajdiff.evaluation.paper_tables import load_samples
    from trajdiff.infra.io import DataError

    row = {"problem_id": [0], "method": ["uniform"], "model_seed": [0], "sample_idx": [0], "x": [[1.0, 2.0]]}
    pq.write_table(pa.table({**row, "violation": [0.5]}), tmp_path / "uniform.parquet")
    df = load_samples(tmp_path, [0], methods=("uniform",))
    assert "x" not in df and df.violation.tolist() == [0.5]
    assert load_samples(tmp_path, [0], methods=("uniform",), with_x=True).x.iloc[0].tolist() == [1.0, 2.0]
    (tmp_path / "uniform.parquet").write_bytes(b"PAR1 not really parquet")
    with pytest.raises(DataError, match=r"uniform.parquet: not a readable Parquet file"):
        load_samples(tmp_path, [0], methods=("uniform",))
