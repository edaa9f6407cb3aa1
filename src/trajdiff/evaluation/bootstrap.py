"""Two-level paired bootstraps over model seeds and problems: the intervals of every claim (Tables 1-2)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from trajdiff.arms import PRIMARY
from trajdiff.problems import FEASIBLE_TOL

QUANTILES = {"q25": 0.25, "median": 0.5}  # bootstrap quantile statistics (lower is better)


def json_float(x) -> float | None:
    """A JSON-safe float: None for NaN / inf / missing."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _weighted_q(sorted_v: np.ndarray, weights: np.ndarray, q: float) -> np.ndarray:
    """np.quantile(linear) of each bootstrap pool without building it.

    Args:
        sorted_v: the method's values, sorted [M]; weights: integer times each value is repeated in each
            replicate's pool [B, M] (0 = left out); q: the quantile.
    Returns:
        [B] quantiles of the pools (NaN for an empty pool).
    """
    cum = np.cumsum(weights, axis=1)
    n = cum[:, -1]
    h = (n - 1) * q
    lo = np.floor(h).astype(np.int64)
    i_lo = np.minimum((cum <= lo[:, None]).sum(1), len(sorted_v) - 1)
    i_hi = np.minimum((cum <= np.minimum(lo + 1, n - 1)[:, None]).sum(1), len(sorted_v) - 1)
    out = sorted_v[i_lo] + (h - lo) * (sorted_v[i_hi] - sorted_v[i_lo])
    return np.where(n > 0, out, np.nan)


def _stat_fn(g: pd.DataFrame, problems: np.ndarray, stat: str, value: str):
    """(seed counts [B, S], problem counts [B, P]) -> stat of one method's bootstrap pools [B].

    A row of seed s and problem p enters replicate b's pool seed_counts[b, s] * problem_counts[b, p] times,
    so one function serves the problem-only bootstrap (seed counts all 1) and the two-level one.
    Returns:
        (the function, the method's sorted model seeds [S]).
    """
    seeds = np.sort(g.model_seed.unique())
    p_own, s_own = np.searchsorted(problems, g.problem_id.to_numpy()), np.searchsorted(seeds, g.model_seed.to_numpy())
    v = g[value].to_numpy(float)
    if stat == "feasible_permille":
        cell = s_own * len(problems) + p_own
        shape = (len(seeds), len(problems))
        feas = np.bincount(cell, weights=(v < FEASIBLE_TOL), minlength=shape[0] * shape[1]).reshape(shape)
        size = np.bincount(cell, minlength=shape[0] * shape[1]).reshape(shape).astype(float)

        def fn(cs, cp):
            return 1000.0 * np.einsum("bs,sp,bp->b", cs, feas, cp) / np.einsum("bs,sp,bp->b", cs, size, cp)

        return fn, seeds
    if stat in QUANTILES:
        fin = np.isfinite(v)
        order = np.argsort(v[fin], kind="stable")
        sorted_v, po, so = v[fin][order], p_own[fin][order], s_own[fin][order]
        return (lambda cs, cp: _weighted_q(sorted_v, cs[:, so] * cp[:, po], QUANTILES[stat])), seeds
    raise ValueError(f"stat must be one of {sorted(QUANTILES) + ['feasible_permille']}, got {stat!r}")


def _counts(idx: np.ndarray, n: int) -> np.ndarray:
    """Draw indices [B, k] -> how often each of n items is drawn, per replicate [B, n]."""
    b = len(idx)
    return np.bincount((idx + n * np.arange(b)[:, None]).ravel(), minlength=b * n).reshape(b, n)


def paired_bootstrap(
    samples: pd.DataFrame,
    *,
    a: str = PRIMARY[0],
    b: str = PRIMARY[1],
    stat: str = "q25",
    n_boot: int = 2000,
    seed: int = 0,
    value: str = "violation",
    resample_seeds: bool = True,
    chunk: int = 250,
) -> dict:
    """Paired bootstrap of stat(a) - stat(b) over the pooled samples of all model seeds.

    Two levels (resample_seeds=True, the claims' interval): each replicate draws each method's model seeds
    with replacement (independently: seed i of a and of b are different trainings), then the problems with
    replacement (the same problems for both methods), and pools the rows of the drawn seeds at the drawn
    problems. With resample_seeds=False only the problems are drawn: the interval *given these trained
    models*, which ignores seed-to-seed spread. The problem draws are the same in both modes.

    Args:
        samples: rows of both methods (problem_id, model_seed, method and the value column).
        a, b: the methods compared; stat: 'q25' or 'median' (a better if lower) or 'feasible_permille'
            (share of value < 1e-3, better if higher); value: the column the statistic is taken of.
        n_boot: replicates; seed: numpy Generator seed; chunk: replicates evaluated at once (memory).
    Returns:
        estimate (on the data), lo / hi (95 % percentile interval), p_a_better (share of replicates in
        which a is better), resampled ('seeds+problems' or 'problems'), n_problems, n_seeds_a, n_seeds_b,
        n_boot, stat, a, b.
    """
    ga, gb = samples[samples.method == a], samples[samples.method == b]
    problems = np.intersect1d(ga.problem_id.unique(), gb.problem_id.unique())
    base = {
        "stat": stat,
        "a": a,
        "b": b,
        "n_boot": int(n_boot),
        "n_problems": int(len(problems)),
        "resampled": "seeds+problems" if resample_seeds else "problems",
    }
    if not len(problems):
        return {**base, "n_seeds_a": 0, "n_seeds_b": 0, "estimate": None, "lo": None, "hi": None, "p_a_better": None}
    ga, gb = ga[ga.problem_id.isin(problems)], gb[gb.problem_id.isin(problems)]
    (fa, sa), (fb, sb) = _stat_fn(ga, problems, stat, value), _stat_fn(gb, problems, stat, value)
    base.update(n_seeds_a=int(len(sa)), n_seeds_b=int(len(sb)))
    ones = np.ones((1, len(problems)), dtype=np.int64)
    estimate = float((fa(np.ones((1, len(sa))), ones) - fb(np.ones((1, len(sb))), ones))[0])
    d = _replicate_diffs(fa, fb, (len(problems), len(sa), len(sb)), n_boot, seed, resample_seeds, chunk)
    d = d[np.isfinite(d)]
    lo, hi = np.quantile(d, [0.025, 0.975]) if len(d) else (None, None)
    better = d > 0 if stat == "feasible_permille" else d < 0
    return {
        **base,
        "estimate": json_float(estimate),
        "lo": json_float(lo),
        "hi": json_float(hi),
        "p_a_better": json_float(better.mean()) if len(d) else None,
    }


def _replicate_diffs(fa, fb, sizes: tuple[int, int, int], n_boot: int, seed: int, resample_seeds: bool, chunk: int):
    """[n_boot] replicates of stat(a) - stat(b): the problem and seed draws, all made up front from one Generator
    (problems, then a's seeds, then b's), evaluated `chunk` replicates at a time. sizes: (problems, seeds a, b)."""
    n_p, n_a, n_b = sizes
    rng = np.random.default_rng(seed)
    idx_p = rng.integers(0, n_p, size=(n_boot, n_p))
    idx_a = rng.integers(0, n_a, size=(n_boot, n_a))
    idx_b = rng.integers(0, n_b, size=(n_boot, n_b))
    diffs = []
    for i in range(0, n_boot, chunk):
        cp = _counts(idx_p[i : i + chunk], n_p)
        ca = _counts(idx_a[i : i + chunk], n_a) if resample_seeds else np.ones((len(cp), n_a), np.int64)
        cb = _counts(idx_b[i : i + chunk], n_b) if resample_seeds else np.ones((len(cp), n_b), np.int64)
        diffs.append(fa(ca, cp) - fb(cb, cp))
    return np.concatenate(diffs)


def seed_pair_wins(
    samples: pd.DataFrame, *, a: str = PRIMARY[0], b: str = PRIMARY[1], stat: str = "q25", value: str = "violation"
) -> dict:
    """How many (seed of a, seed of b) model pairs favour a, each pair compared on the problems both have.

    Returns:
        wins (pairs where a is strictly better), ties, pairs, and per_pair: [[seed_a, seed_b, stat_a - stat_b]].
    """
    ga, gb = samples[samples.method == a], samples[samples.method == b]
    problems = np.intersect1d(ga.problem_id.unique(), gb.problem_id.unique())
    if not len(problems):
        return {"stat": stat, "a": a, "b": b, "wins": 0, "ties": 0, "pairs": 0, "per_pair": []}
    ga, gb = ga[ga.problem_id.isin(problems)], gb[gb.problem_id.isin(problems)]
    (fa, sa), (fb, sb) = _stat_fn(ga, problems, stat, value), _stat_fn(gb, problems, stat, value)
    ones = lambda s: np.ones((len(s), len(problems)), dtype=np.int64)  # noqa: E731
    per_a, per_b = fa(np.eye(len(sa), dtype=np.int64), ones(sa)), fb(np.eye(len(sb), dtype=np.int64), ones(sb))
    diff = per_a[:, None] - per_b[None, :]
    better = diff > 0 if stat == "feasible_permille" else diff < 0
    return {
        "stat": stat,
        "a": a,
        "b": b,
        "wins": int(better.sum()),
        "ties": int((diff == 0).sum()),
        "pairs": int(diff.size),
        "per_pair": [[int(x), int(y), json_float(diff[i, j])] for i, x in enumerate(sa) for j, y in enumerate(sb)],
    }


def ci_excludes_zero(boot: dict) -> bool:
    """True when the bootstrap interval lies strictly on one side of 0."""
    lo, hi = boot.get("lo"), boot.get("hi")
    return lo is not None and hi is not None and (lo > 0 or hi < 0)
