"""Paper Tables 1-2: raw-sample violation statistics, paired problem bootstrap, warm-start statistics."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from .problems import FEASIBLE_TOL

METHOD_ORDER = ("constrained", "vanilla", "uniform")
BEST_KNOWN_TOL = 1e-3  # rel_objective below this counts as reaching the best known optimum
_QUANTILES = {"q25": 0.25, "median": 0.5}  # bootstrap quantile statistics (lower is better)


def _f(x) -> float | None:
    """A JSON-safe float: None for NaN / inf / missing."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def ordered_methods(methods) -> list[str]:
    """Methods in the paper's order (constrained, vanilla, uniform), unknown ones after, sorted."""
    present = set(methods)
    return [m for m in METHOD_ORDER if m in present] + sorted(present - set(METHOD_ORDER))


def violation_stats(v: np.ndarray) -> dict:
    """Table 1 statistics of one set of violations.

    Args:
        v: violations V [n]; a non-finite V counts as infeasible and is left out of the moments.
    Returns:
        n, mean, std (ddof 1), q25, median (numpy linear interpolation), feasible_permille
        (share of V < 1e-3, in per mille); None where undefined.
    """
    v = np.asarray(v, dtype=float).ravel()
    fin = v[np.isfinite(v)]
    q25, med = np.quantile(fin, [0.25, 0.5]) if len(fin) else (None, None)
    return {"n": int(len(v)), "mean": _f(fin.mean()) if len(fin) else None,
            "std": _f(fin.std(ddof=1)) if len(fin) > 1 else None, "q25": _f(q25), "median": _f(med),
            "feasible_permille": _f((v < FEASIBLE_TOL).mean() * 1000) if len(v) else None}


def load_samples(sample_dir: str | Path, seeds, *, methods=("constrained", "vanilla"), uniform: bool = True,
                 with_x: bool = False) -> pd.DataFrame:
    """All sample rows of one problem: <method>-<seed>.parquet per method and seed, plus uniform.parquet.

    Args:
        sample_dir: samples/<problem>; seeds: the model seeds; methods: the model variants;
        uniform: also read uniform.parquet; with_x: keep the (large) x column.
    Returns:
        the concatenated rows (method as plain str).
    """
    d = Path(sample_dir)
    paths = [d / f"{m}-{s}.parquet" for m in methods for s in seeds] + ([d / "uniform.parquet"] if uniform else [])
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise FileNotFoundError(f"missing sample files: {missing}")
    frames = [pq.read_table(p, columns=[c for c in pq.read_schema(p).names if with_x or c != "x"]).to_pandas() for p in paths]
    out = pd.concat(frames, ignore_index=True)
    return out.assign(method=out.method.astype(str))


def _term_columns(df: pd.DataFrame) -> list[str]:
    return [c for c in df.columns if c.startswith("v_")]


def table1(samples: pd.DataFrame) -> dict:
    """Table 1 per method.

    Args:
        samples: rows of samples/<problem>/*.parquet (method, model_seed, violation, v_<term>...).
    Returns:
        {method: {"pooled": stats over all seeds, "per_seed": {"<seed>": stats},
        "seed_spread": {mean, q25, feasible_permille: std over seeds (ddof 1)} or None with < 2 seeds,
        "terms": {term: mean of v_<term>}}}.
    """
    out = {}
    terms = _term_columns(samples)
    for method, g in samples.groupby("method", sort=False):
        per_seed = {str(int(s)): violation_stats(gs.violation.to_numpy()) for s, gs in g.groupby("model_seed")}
        spread = None
        if len(per_seed) > 1:
            frame = pd.DataFrame(per_seed.values(), dtype=float)
            spread = {k: _f(frame[k].std(ddof=1)) for k in ("mean", "q25", "feasible_permille")}
        out[method] = {"pooled": violation_stats(g.violation.to_numpy()), "per_seed": per_seed,
                       "seed_spread": spread, "terms": {c[2:]: _f(g[c].mean()) for c in terms}}
    return {m: out[m] for m in ordered_methods(out)}


def _weighted_q(sorted_v: np.ndarray, owner: np.ndarray, counts: np.ndarray, q: float) -> np.ndarray:
    """np.quantile(linear) of each bootstrap pool without building it.

    Args:
        sorted_v: the method's violations, sorted [M]; owner: problem index of each [M];
        counts: times each problem is drawn, per replicate [B, P]; q: the quantile.
    Returns:
        [B] quantiles of the pools in which value j is repeated counts[b, owner[j]] times.
    """
    cum = np.cumsum(counts[:, owner], axis=1)
    n = cum[:, -1]
    h = (n - 1) * q
    lo = np.floor(h).astype(np.int64)
    i_lo = (cum <= lo[:, None]).sum(1)
    i_hi = (cum <= np.minimum(lo + 1, n - 1)[:, None]).sum(1)
    return sorted_v[i_lo] + (h - lo) * (sorted_v[i_hi] - sorted_v[i_lo])


def _stat_fn(g: pd.DataFrame, problems: np.ndarray, stat: str, value: str):
    """counts [B, P] -> stat of the bootstrap pools of one method (sufficient statistics per problem)."""
    owner_all = np.searchsorted(problems, g.problem_id.to_numpy())
    v = g[value].to_numpy(float)
    if stat == "feasible_permille":
        feas = np.bincount(owner_all, weights=(v < FEASIBLE_TOL), minlength=len(problems))
        size = np.bincount(owner_all, minlength=len(problems)).astype(float)
        return lambda c: 1000.0 * (c @ feas) / (c @ size)
    if stat in _QUANTILES:
        fin = np.isfinite(v)
        order = np.argsort(v[fin], kind="stable")
        sorted_v, owner = v[fin][order], owner_all[fin][order]
        return lambda c: _weighted_q(sorted_v, owner, c, _QUANTILES[stat])
    raise ValueError(f"stat must be one of {sorted(_QUANTILES) + ['feasible_permille']}, got {stat!r}")


def paired_bootstrap(samples: pd.DataFrame, *, a: str = "constrained", b: str = "vanilla", stat: str = "q25",
                     n_boot: int = 2000, seed: int = 0, value: str = "violation", chunk: int = 250) -> dict:
    """Problem-level paired bootstrap of stat(a) - stat(b) over the pooled samples (all seeds).

    Args:
        samples: rows of both methods (problem_id, method and the value column).
        a, b: the methods compared; stat: 'q25' or 'median' (a better if lower) or 'feasible_permille'
            (share of value < 1e-3, better if higher); value: the column the statistic is taken of.
        n_boot: replicates; seed: numpy Generator seed; chunk: replicates evaluated at once (memory).
    Returns:
        estimate (on the data), lo / hi (95 % percentile interval), p_a_better (share of replicates in
        which a is better), n_problems, n_boot, stat, a, b.
    """
    ga, gb = samples[samples.method == a], samples[samples.method == b]
    problems = np.intersect1d(ga.problem_id.unique(), gb.problem_id.unique())
    base = {"stat": stat, "a": a, "b": b, "n_boot": int(n_boot), "n_problems": int(len(problems))}
    if not len(problems):
        return {**base, "estimate": None, "lo": None, "hi": None, "p_a_better": None}
    ga, gb = ga[ga.problem_id.isin(problems)], gb[gb.problem_id.isin(problems)]
    fa, fb = _stat_fn(ga, problems, stat, value), _stat_fn(gb, problems, stat, value)
    ones = np.ones((1, len(problems)), dtype=np.int64)
    estimate = float((fa(ones) - fb(ones))[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(problems), size=(n_boot, len(problems)))
    diffs = []
    for i in range(0, n_boot, chunk):
        part = idx[i: i + chunk]
        counts = np.bincount((part + len(problems) * np.arange(len(part))[:, None]).ravel(),
                             minlength=len(part) * len(problems)).reshape(len(part), len(problems))
        diffs.append(fa(counts) - fb(counts))
    d = np.concatenate(diffs)
    lo, hi = np.quantile(d, [0.025, 0.975])
    better = d > 0 if stat == "feasible_permille" else d < 0
    return {**base, "estimate": _f(estimate), "lo": _f(lo), "hi": _f(hi), "p_a_better": _f(better.mean())}


def ci_excludes_zero(boot: dict) -> bool:
    """True when the bootstrap interval lies strictly on one side of 0."""
    lo, hi = boot.get("lo"), boot.get("hi")
    return lo is not None and hi is not None and (lo > 0 or hi < 0)


def table2(warm: pd.DataFrame) -> dict:
    """Table 2 per method from tables/<problem>/warmstart.parquet rows.

    Args:
        warm: one row per warm start (method, converged, total_time_s, solve_wall_s, iterations, rel_objective).
    Returns:
        {method: {n, n_converged, converged_rate (over all runs), and over converged runs only:
        time_mean, time_std (ddof 1), time_q25, time_median (total_time_s), solve_median (solve_wall_s),
        iterations_mean, iterations_median, rel_objective_mean, rel_objective_median,
        best_known_rate (share with rel_objective < 1e-3)}}; None where undefined.
    """
    w = warm.assign(converged=warm.converged.astype(bool))
    ok = w[w.converged].assign(at_best=lambda d: (d.rel_objective < BEST_KNOWN_TOL).astype(float))
    n = w.groupby("method").size()
    g = ok.groupby("method")
    stats = pd.DataFrame({
        "n_converged": g.size(), "time_mean": g.total_time_s.mean(), "time_std": g.total_time_s.std(ddof=1),
        "time_q25": g.total_time_s.quantile(0.25), "time_median": g.total_time_s.median(),
        "solve_median": g.solve_wall_s.median(), "iterations_mean": g.iterations.mean(),
        "iterations_median": g.iterations.median(), "rel_objective_mean": g.rel_objective.mean(),
        "rel_objective_median": g.rel_objective.median(), "best_known_rate": g.at_best.mean(),
    }).reindex(n.index)
    stats["n_converged"] = stats.n_converged.fillna(0)
    out = {}
    for method in ordered_methods(n.index):
        row = stats.loc[method]
        out[method] = {"n": int(n[method]), "n_converged": int(row.n_converged),
                       "converged_rate": _f(row.n_converged / n[method]),
                       **{k: _f(row[k]) for k in stats.columns if k != "n_converged"}}
    return out


def time_bootstraps(warm: pd.DataFrame, *, n_boot: int = 2000, seed: int = 0) -> dict:
    """Paired problem bootstraps of the median total time of converged warm starts.

    Args:
        warm: warm-start rows (problem_id, method, converged, total_time_s).
    Returns:
        {"<a>_vs_<b>": paired_bootstrap result} for constrained/vanilla vs uniform and constrained vs vanilla,
        for the pairs whose methods are both present.
    """
    ok = warm[warm.converged.astype(bool)]
    have = set(ok.method)
    pairs = [("constrained", "uniform"), ("vanilla", "uniform"), ("constrained", "vanilla")]
    return {f"{a}_vs_{b}": paired_bootstrap(ok, a=a, b=b, stat="median", value="total_time_s", n_boot=n_boot, seed=seed)
            for a, b in pairs if a in have and b in have}


def table1_frame(t1: dict) -> pd.DataFrame:
    """The flat table1.csv: one row per method with its pooled statistics."""
    return pd.DataFrame([{"method": m, **d["pooled"]} for m, d in t1.items()])


def ecdf(v: np.ndarray, *, floor: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF points (sorted values clipped below at floor for log axes, cumulative shares)."""
    v = np.asarray(v, float)
    v = np.sort(np.clip(v[np.isfinite(v)], floor, None))
    return v, np.arange(1, len(v) + 1) / max(len(v), 1)
