"""Paper Tables 1-2: raw-sample violation and warm-start statistics (their intervals: trajdiff.evaluation.bootstrap)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from trajdiff import arms
from trajdiff.arms import BASELINE, PRIMARY
from trajdiff.evaluation.bootstrap import json_float, paired_bootstrap, seed_pair_wins
from trajdiff.infra.io import DataError, read_parquet
from trajdiff.problems import FEASIBLE_TOL

BEST_KNOWN_TOL = 1e-3  # rel_objective below this counts as reaching the best known optimum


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
    return {
        "n": int(len(v)),
        "mean": json_float(fin.mean()) if len(fin) else None,
        "std": json_float(fin.std(ddof=1)) if len(fin) > 1 else None,
        "q25": json_float(q25),
        "median": json_float(med),
        "feasible_permille": json_float((v < FEASIBLE_TOL).mean() * 1000) if len(v) else None,
    }


def load_samples(sample_dir: str | Path, seeds, *, methods=(*PRIMARY, BASELINE), with_x: bool = False) -> pd.DataFrame:
    """All sample rows of one problem and split: <arm>-<seed>.parquet per seeded arm and seed, <arm>.parquet else.

    Args:
        sample_dir: samples/<split>/<problem>; seeds: the model seeds; methods: the arms (trajdiff.arms);
        with_x: keep the (large) x column.
    Returns:
        the concatenated rows (method as plain str), arms in registry order.
    Raises:
        DataError: naming every missing file (a stage script then stops with the message only).
    """
    d = Path(sample_dir)
    paths = [d / f"{stem}.parquet" for stem in arms.sample_files(methods, seeds)]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise DataError(f"missing sample files: {missing} (run their sample stages: dvc repro)")
    frames = [read_parquet(p, exclude=() if with_x else ("x",)) for p in paths]  # a corrupt file: DataError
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
            spread = {k: json_float(frame[k].std(ddof=1)) for k in ("mean", "q25", "feasible_permille")}
        out[method] = {
            "pooled": violation_stats(g.violation.to_numpy()),
            "per_seed": per_seed,
            "seed_spread": spread,
            "terms": {c[2:]: json_float(g[c].mean()) for c in terms},
        }
    return {m: out[m] for m in arms.ordered(out)}


def table2(warm: pd.DataFrame) -> dict:
    """Table 2 per method from tables/<problem>/warmstart.parquet rows.

    Args:
        warm: one row per warm start (method, converged, total_time_s, solve_wall_s, iterations, rel_objective).
    Returns:
        {method: {n, n_converged, converged_rate (over all runs), and over converged runs only:
        time_mean, time_std (ddof 1), time_q25, time_median (total_time_s), sample_median (sampling time per
        sample), solve_median and solve_mean (solve_wall_s),
        iterations_mean, iterations_median, rel_objective_mean, rel_objective_median,
        best_known_rate (share with rel_objective < 1e-3)}}; None where undefined.
    """
    w = warm.assign(converged=warm.converged.astype(bool))
    ok = w[w.converged].assign(at_best=lambda d: (d.rel_objective < BEST_KNOWN_TOL).astype(float))
    n = w.groupby("method").size()
    g = ok.groupby("method")
    stats = pd.DataFrame(
        {
            "n_converged": g.size(),
            "time_mean": g.total_time_s.mean(),
            "time_std": g.total_time_s.std(ddof=1),
            "time_q25": g.total_time_s.quantile(0.25),
            "time_median": g.total_time_s.median(),
            "sample_median": g.sample_time_s.median(),
            "solve_median": g.solve_wall_s.median(),
            "solve_mean": g.solve_wall_s.mean(),
            "iterations_mean": g.iterations.mean(),
            "iterations_median": g.iterations.median(),
            "rel_objective_mean": g.rel_objective.mean(),
            "rel_objective_median": g.rel_objective.median(),
            "best_known_rate": g.at_best.mean(),
        }
    ).reindex(n.index)
    stats["n_converged"] = stats.n_converged.fillna(0)
    out = {}
    for method in arms.ordered(n.index):
        row = stats.loc[method]
        out[method] = {
            "n": int(n[method]),
            "n_converged": int(row.n_converged),
            "converged_rate": json_float(row.n_converged / n[method]),
            **{k: json_float(row[k]) for k in stats.columns if k != "n_converged"},
        }
    return out


def time_bootstraps(warm: pd.DataFrame, *, n_boot: int = 2000, seed: int = 0, resample_seeds: bool = True) -> dict:
    """Paired bootstraps (two-level unless resample_seeds=False) of the median total time of converged warm starts.

    Args:
        warm: warm-start rows (problem_id, model_seed, method, converged, total_time_s).
    Returns:
        {"<a>_vs_<b>": paired_bootstrap result} for constrained/vanilla vs uniform and constrained vs vanilla,
        for the pairs whose methods are both present.
    """
    ok = warm[warm.converged.astype(bool)]
    have = set(ok.method)
    pairs = arms.comparisons(have)
    return {
        f"{a}_vs_{b}": paired_bootstrap(
            ok, a=a, b=b, stat="median", value="total_time_s", n_boot=n_boot, seed=seed, resample_seeds=resample_seeds
        )
        for a, b in pairs
        if a in have and b in have
    }


def candidate_batches(warm: pd.DataFrame, ks=(1, 5, 10)) -> dict:
    """What a user gets from a batch of k candidates per problem, sampled together and solved in parallel.

    Per (method, model seed, problem) the first k starts (sample_idx < k) form one batch. Time to the first
    converged candidate = k x the sampling time per sample (the batch is sampled at once; its amortised cost)
    + the shortest solve wall time among the converged candidates. Best objective = the lowest objective
    among the converged candidates, relative to the best known.

    Args:
        warm: warmstart.parquet rows; ks: batch sizes (those above the samples per problem are skipped).
    Returns:
        {method: {"<k>": {n_batches, any_converged_rate, time_to_first_median, time_to_first_mean,
        best_rel_objective_mean, best_rel_objective_median, at_best_rate}}}; times over batches with a
        converged candidate, at_best_rate over all batches.
    """
    w = warm.assign(converged=warm.converged.astype(bool))
    out: dict = {m: {} for m in arms.ordered(w.method.unique())}
    for k in ks:
        sel = w[w.sample_idx < k]
        if not len(sel) or sel.groupby(["method", "model_seed", "problem_id"]).size().max() < k:
            continue
        sel = sel.assign(wall_ok=sel.solve_wall_s.where(sel.converged), obj_ok=sel.objective.where(sel.converged))
        g = sel.groupby(["method", "model_seed", "problem_id"])
        batch = pd.DataFrame(
            {
                "any": g.converged.any(),
                "t_sample": g.sample_time_s.first() * k,
                "wall": g.wall_ok.min(),
                "obj": g.obj_ok.min(),
                "best": g.best_known.first(),
            }
        )
        batch["t_first"] = batch.t_sample + batch.wall
        batch["rel"] = batch.obj / batch.best - 1.0
        for m, d in batch.groupby(level="method"):
            ok = d[d["any"]]
            out[m][str(k)] = {
                "n_batches": int(len(d)),
                "any_converged_rate": json_float(d["any"].mean()),
                "time_to_first_median": json_float(ok.t_first.median()),
                "time_to_first_mean": json_float(ok.t_first.mean()),
                "best_rel_objective_mean": json_float(ok.rel.mean()),
                "best_rel_objective_median": json_float(ok.rel.median()),
                "at_best_rate": json_float((d.rel < BEST_KNOWN_TOL).mean()),
            }
    return out


def table1_frame(t1: dict) -> pd.DataFrame:
    """The flat table1.csv: one row per method with its pooled statistics."""
    return pd.DataFrame([{"method": m, **d["pooled"]} for m, d in t1.items()])


def headline(t1: dict, boot: dict) -> dict:
    """The few numbers an experiment comparison needs: q25 and feasible ratio of constrained and vanilla, the
    two-level constrained - vanilla intervals and the feasible ratio of the sampling-time arms not built on vanilla
    (metrics/headline/<split>/<problem>.json, the stage's declared metric).

    The intervals keep only their bounds (the estimate is the difference of the two arms' columns beside them), so
    `dvc exp show` stays under 60 metric columns with two problems (issue #13); the rest is in table1.json.
    """
    out = {m: {k: d["pooled"][k] for k in ("q25", "feasible_permille")} for m, d in t1.items() if m in PRIMARY}
    out["delta"] = {s: {k: b[k] for k in ("lo", "hi")} for s, b in boot.items()}
    refine = {
        m: d["pooled"]["feasible_permille"]
        for m, d in t1.items()
        if arms.get_arm(m).sampling_time and arms.root(m) != PRIMARY[1]
    }
    if refine:  # the sampling-time arms but those of vanilla: their feasible ratio only (dvc exp show stays readable)
        out["refined_feasible_permille"] = refine
    return out


def log_violation_quantiles(samples: pd.DataFrame, *, levels: int = 101, floor: float = 1e-6) -> pd.DataFrame:
    """log10 V at evenly spaced quantile levels, one column per method: the ECDF as a DVC plot can draw it.

    Returns:
        columns level (0..1) and one per method (log10 of V clipped below at floor).
    """
    q = np.linspace(0.0, 1.0, levels)
    cols = {"level": q}
    for m in arms.ordered(samples.method.unique()):
        v = samples.violation[samples.method == m].to_numpy(float)
        v = v[np.isfinite(v)]
        cols[m] = np.log10(np.clip(np.quantile(v, q), floor, None)) if len(v) else np.full(levels, np.nan)
    return pd.DataFrame(cols)


def ecdf(v: np.ndarray, *, floor: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF points (sorted values clipped below at floor for log axes, cumulative shares)."""
    v = np.asarray(v, float)
    v = np.sort(np.clip(v[np.isfinite(v)], floor, None))
    return v, np.arange(1, len(v) + 1) / max(len(v), 1)


def with_rel_objective(samples: pd.DataFrame, best: pd.Series) -> pd.DataFrame:
    """Add rel_objective = t_f / best known - 1 to the feasible rows of problems with a best known (NaN else).

    Args:
        samples: rows with x (t_f first), violation, problem_id; best: best known objective per problem_id.
    """
    tf = np.array([x[0] for x in samples.x]) if len(samples) else np.zeros(0)
    ref = samples.problem_id.map(best).to_numpy(float)
    rel = np.where(samples.violation.to_numpy() < FEASIBLE_TOL, tf / ref - 1.0, np.nan)
    return samples.assign(rel_objective=rel)


def objective_stats(samples: pd.DataFrame) -> dict:
    """Per arm: how good its feasible samples are before any NLP solve (rel_objective of with_rel_objective).

    Returns:
        {arm: {n_feasible_scored (feasible samples of problems with a best known), rel_objective_mean,
        rel_objective_median, within_1pct_permille (share of those within 1 % of the best known)}}.
    """
    out = {}
    for m in arms.ordered(samples.method.unique()):
        r = samples.rel_objective[samples.method == m].to_numpy(float)
        r = r[np.isfinite(r)]
        out[m] = {
            "n_feasible_scored": int(len(r)),
            "rel_objective_mean": json_float(r.mean()) if len(r) else None,
            "rel_objective_median": json_float(np.median(r)) if len(r) else None,
            "within_1pct_permille": json_float((r < 0.01).mean() * 1000) if len(r) else None,
        }
    return out


def refined_comparisons(samples: pd.DataFrame, *, n_boot: int, seed: int) -> dict:
    """Two-level paired bootstraps of each sampling-time (refine or guided) arm against the arms it is compared with.

    Stats: feasible_permille and q25 of V over all samples; median rel_objective over the feasible samples
    (problems where both arms have one), lower is better.
    Returns:
        {"<a>_vs_<b>": {"feasible_permille": ..., "q25": ..., "rel_objective_median": ...}}.
    """
    present = set(samples.method)
    feasible = samples[np.isfinite(samples.rel_objective)] if "rel_objective" in samples else samples.iloc[:0]
    out = {}
    for a, b in arms.comparisons(present):
        if not arms.get_arm(a).sampling_time:
            continue
        out[f"{a}_vs_{b}"] = {
            **_violation_bootstraps(samples, a, b, n_boot=n_boot, seed=seed),
            "rel_objective_median": paired_bootstrap(
                feasible, a=a, b=b, stat="median", value="rel_objective", n_boot=n_boot, seed=seed
            ),
        }
    return out


def trained_comparisons(samples: pd.DataFrame, *, n_boot: int, seed: int) -> dict:
    """Two-level paired bootstraps and seed-pair wins of each trained arm against the trained arms it is compared
    with, beyond the paper's pair (whose are table1.json's "bootstrap" and "seed_pairs"): constrained_x0 - vanilla.

    Returns:
        {"<a>_vs_<b>": {"feasible_permille": ..., "q25": ..., "seed_pairs_q25": seed_pair_wins(...)}}.
    """
    out = {}
    for a, b in arms.comparisons(set(samples.method)):
        if not (arms.get_arm(a).trained and arms.get_arm(b).trained) or (a, b) == tuple(PRIMARY):
            continue
        out[f"{a}_vs_{b}"] = {
            **_violation_bootstraps(samples, a, b, n_boot=n_boot, seed=seed),
            "seed_pairs_q25": seed_pair_wins(samples, a=a, b=b, stat="q25"),
        }
    return out


def _violation_bootstraps(samples: pd.DataFrame, a: str, b: str, *, n_boot: int, seed: int) -> dict:
    """Two-level paired bootstraps of a - b: the feasible ratio and the q25 of V over all samples."""
    stats = ("feasible_permille", "q25")
    return {s: paired_bootstrap(samples, a=a, b=b, stat=s, n_boot=n_boot, seed=seed) for s in stats}
