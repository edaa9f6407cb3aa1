"""Offline data: sample instances per split, solve each from many random starts, keep the optima."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from trajdiff.infra.config import keyword_group, no_other_keywords
from trajdiff.infra.io import DataError, read_parquet, write_parquet
from trajdiff.problems import FEASIBLE_TOL, Normaliser, Problem
from trajdiff.solving.parallel import SolverSpec, solve_many

SPLIT_OFFSETS = {"train": 0, "val": 1_000_000, "test": 2_000_000}


def split_instances(problem: Problem, *, seed: int, n_train: int, n_val: int, n_test: int) -> pd.DataFrame:
    """Instances from disjoint seed ranges, one row each: problem_id (= seed), split, seed, p."""
    rows = []
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        seeds, params = problem.sample_instances(n, seed + SPLIT_OFFSETS[split])
        rows += [{"problem_id": int(s), "split": split, "seed": int(s), "p": p} for s, p in zip(seeds, params)]
    return pd.DataFrame(rows)


def random_starts(problem: Problem, instances: pd.DataFrame, *, starts: int, test_starts: int, seed: int):
    """Uniform random guesses per instance, each instance from its own generator."""
    ids, start_idx, guesses = [], [], []
    for pid, split in zip(instances.problem_id, instances.split):
        n = test_starts if split == "test" else starts
        guesses.append(problem.random_guesses(np.random.default_rng([seed, int(pid)]), n))
        ids.append(np.full(n, pid))
        start_idx.append(np.arange(n))
    return np.concatenate(ids), np.concatenate(start_idx), np.concatenate(guesses)


def violation_of(problem: Problem, x: np.ndarray, p: np.ndarray, batch: int = 4096) -> np.ndarray:
    """Torch V in float64 for many (x, p) pairs; NaN rows give NaN."""
    import torch  # here, not at the top: the stages that only read the data (evaluate, report) never load torch

    out = []
    for i in range(0, len(x), batch):
        with torch.no_grad():
            out.append(problem.violation(torch.as_tensor(x[i : i + batch]), torch.as_tensor(p[i : i + batch])).numpy())
    return np.concatenate(out) if out else np.zeros(0)


def dedupe_mask(ids: np.ndarray, x: np.ndarray, keep: np.ndarray, tol: float) -> np.ndarray:
    """keep & not a duplicate (max |dx| < tol) of an earlier kept solution of the same instance."""
    out = keep.copy()
    for pid in np.unique(ids[keep]):
        rows = np.flatnonzero((ids == pid) & keep)
        chosen: list[int] = []
        for r in rows:
            if chosen and np.min(np.abs(x[chosen] - x[r]).max(1)) < tol:
                out[r] = False
            else:
                chosen.append(r)
    return out


def instances_table(problem: Problem, instances: pd.DataFrame) -> pa.Table:
    """problems.parquet: problem_id, split, seed and the parameters in physical units."""
    cols = {
        "problem_id": instances.problem_id.to_numpy(np.int64),
        "split": instances.split.tolist(),
        "seed": instances.seed.to_numpy(np.int64),
    }
    P = np.stack(instances.p.to_numpy()) if len(instances) else np.zeros((0, problem.param_dim))
    return pa.table({**cols, **problem.param_columns(P)})


def params_from_table(problem: Problem, table: pd.DataFrame) -> np.ndarray:
    """The inverse of instances_table: rows -> p [n, param_dim]."""
    return problem.params_from_columns(table)


@dataclass(frozen=True)
class GenerateSizes:
    """What the generate stage draws and keeps (params.yaml's generate.<problem>, less max_iter and tie_break).

    Attributes:
        n_train, n_val, n_test: instances per split; starts: random starts per train / val instance;
        test_starts: random starts per test instance; seed: the instances' and the starts' seed;
        dedupe_tol: two kept solutions of an instance within this (max |dx|) are one.
    """

    n_train: int
    n_val: int
    n_test: int
    starts: int
    test_starts: int
    seed: int
    dedupe_tol: float


def generate(
    problem: Problem,
    spec: SolverSpec,
    out_dir: Path,
    *,
    workers: int,
    progress: bool = True,
    cluster: str | None = None,
    sizes: GenerateSizes | None = None,
    **keywords,
) -> tuple[dict, pa.Table]:
    """Run the whole generate stage for one problem; writes its parquet files atomically.

    Writes out_dir/problems.parquet, solutions.parquet and attempts.parquet (every start:
    status, iterations, objective, V, kept), all independent of the worker count.

    Args:
        problem, spec: the problem and its solver; out_dir: where the parquet files go.
        workers: solver processes; progress: a progress bar; cluster: a dask scheduler address, or None.
        sizes: GenerateSizes, or its fields as keywords (n_train, n_val, n_test, starts, test_starts, seed,
            dedupe_tol; each required).
    Returns:
        metrics dict and the per-solve timings (CPU and wall seconds, measured in the worker).
    Raises:
        TypeError: a missing size or an unknown keyword.
    """
    sizes = keyword_group(GenerateSizes, sizes, keywords)
    no_other_keywords(keywords, "generate")
    t0 = time.perf_counter()
    n = {"n_train": sizes.n_train, "n_val": sizes.n_val, "n_test": sizes.n_test}
    instances = split_instances(problem, seed=sizes.seed, **n)
    ids, start_idx, guesses = random_starts(
        problem, instances, starts=sizes.starts, test_starts=sizes.test_starts, seed=sizes.seed
    )
    p_by_id = dict(zip(instances.problem_id, instances.p))
    params = np.stack([p_by_id[i] for i in ids])
    results = solve_many(
        spec, params, guesses, workers=workers, desc=f"generate {problem.name}", progress=progress, cluster=cluster
    )
    x, success = np.stack([r.x for r in results]), np.array([r.success for r in results])
    V, keep = _kept_solves(problem, x, success, params)
    kept = dedupe_mask(ids, x, keep, sizes.dedupe_tol)
    sel = np.flatnonzero(kept)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_parquet(instances_table(problem, instances), out_dir / "problems.parquet")
    write_parquet(_solutions_table(ids, start_idx, x, results, sel), out_dir / "solutions.parquet")
    write_parquet(_attempts_table(spec, ids, start_idx, results, V, kept), out_dir / "attempts.parquet")
    cpu = np.array([r.cpu_s for r in results])
    metrics = _metrics(instances, ids[sel], results, keep, cpu, wall=time.perf_counter() - t0, workers=workers)
    metrics |= _tie_break_metrics(spec, results)
    timings = pa.table(
        {"problem_id": ids, "start_idx": start_idx, "cpu_s": cpu, "wall_s": np.array([r.wall_s for r in results])}
    )
    return metrics, timings


def _kept_solves(problem: Problem, x: np.ndarray, success: np.ndarray, params: np.ndarray):
    """V of every solve (NaN for a non-finite x) and the solves kept before dedupe: converged, feasible, t_f ok."""
    V = violation_of(problem, np.nan_to_num(x, nan=0.0), params)
    V[~np.isfinite(x).all(1)] = np.nan
    tf_ok = x[:, 0] <= problem.tf_filter + 1e-9
    return V, success & (V < FEASIBLE_TOL) & tf_ok


def _tie_break_status(results) -> np.ndarray:
    return np.array([r.tie_break for r in results])


def _attempts_table(spec: SolverSpec, ids, start_idx, results, V, kept) -> pa.Table:
    """attempts.parquet: every start, its solve and whether it was kept."""
    attempts = pa.table(
        {
            "problem_id": ids.astype(np.int64),
            "start_idx": start_idx.astype(np.int64),
            "status": [r.status for r in results],
            "success": np.array([r.success for r in results]),
            "objective": np.array([r.objective for r in results]),
            "iterations": np.array([r.iterations for r in results], np.int64),
            "violation": V,
            "kept": kept,
        }
    )
    if spec.tie_break != "none":  # the second phase's status per start ("" where phase 1 failed)
        tie_break = _tie_break_status(results)
        attempts = attempts.append_column("tie_break_status", pa.array(tie_break.tolist(), pa.string()))
    return attempts


def _solutions_table(ids, start_idx, x, results, sel) -> pa.Table:
    """solutions.parquet: the kept solves `sel`."""
    return pa.table(
        {
            "problem_id": ids[sel].astype(np.int64),
            "start_idx": start_idx[sel].astype(np.int64),
            "x": [row.tolist() for row in x[sel]],
            "objective": x[sel, 0],
            "iterations": np.array([results[i].iterations for i in sel], np.int64),
            "status": [results[i].status for i in sel],
        }
    )


def _metrics(instances: pd.DataFrame, kept_ids, results, keep, cpu, *, wall: float, workers: int) -> dict:
    """The stage's metrics: rates, solutions per instance, solve times (kept_ids: the instance of each solution)."""
    success = np.array([r.success for r in results])
    split_of = dict(zip(instances.problem_id, instances.split))
    per_inst = pd.Series(kept_ids).value_counts()
    train_ids = [i for i, s in split_of.items() if s == "train"]
    return {
        "n_instances": int(len(instances)),
        "n_solves": int(len(results)),
        "success_rate": float(success.mean()) if len(results) else 0.0,
        "kept_rate": float(keep.mean()) if len(results) else 0.0,
        "n_solutions": int(len(kept_ids)),
        "n_train_solutions": int(sum(split_of[i] == "train" for i in kept_ids)),
        "solutions_per_instance": float(per_inst.reindex(list(split_of), fill_value=0).mean()),
        "train_instances_without_solution": int(sum(1 for i in train_ids if i not in per_inst.index)),
        "solve_cpu_median_s": float(np.median(cpu)),
        "solve_cpu_p90_s": float(np.quantile(cpu, 0.9)),
        "wall_s": wall,
        "solves_per_s": len(results) / wall,
        "workers": workers,
    }


def _tie_break_metrics(spec: SolverSpec, results) -> dict:
    """With a tie-break phase: its name and the share of the starts it ran on that it did not fail."""
    if spec.tie_break == "none":
        return {}
    tie_break = _tie_break_status(results)
    ran = tie_break != ""
    return {
        "tie_break": spec.tie_break,
        "tie_break_success_rate": (
            float(np.mean([not t.startswith("failed") for t in tie_break[ran]])) if ran.any() else 0.0
        ),
    }


def _read_checked(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    if not path.exists():
        raise DataError(f"{path} not found (run the generate stage: dvc repro generate)")
    df = read_parquet(path)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataError(f"{path}: lacks columns {missing}")
    return df


def load_split(
    problem: Problem, data_dir: Path, split: str, *, near_best: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solutions of one split: (x [M, D] physical, p [M, P], problem_id [M]).

    Args:
        near_best: None, every solution (the data's local optima); else only the solutions whose objective is
            within this relative gap of the best of their instance (objective <= best + near_best * |best|).
    Raises:
        DataError: a missing file or column, a solution of another dimension than problem.x_dim, a non-finite
            number, or a solution of a problem_id that problems.parquet does not have.
    """
    data_dir = Path(data_dir)
    probs = _read_checked(data_dir / "problems.parquet", ("problem_id", "split", "obstacles"))
    sols = _read_checked(data_dir / "solutions.parquet", ("problem_id", "x"))
    unknown = np.setdiff1d(sols.problem_id.unique(), probs.problem_id.unique())
    if len(unknown):
        raise DataError(f"{data_dir}/solutions.parquet: problem_ids {unknown[:5].tolist()} not in problems.parquet")
    probs = probs[probs.split == split]
    sols = sols[sols.problem_id.isin(probs.problem_id)]
    if near_best is not None:
        sols = near_best_solutions(sols, near_best, where=data_dir / "solutions.parquet")
    p_by_id = dict(zip(probs.problem_id, params_from_table(problem, probs)))
    x = np.stack(sols.x.to_numpy()) if len(sols) else np.zeros((0, problem.x_dim))
    p = np.stack([p_by_id[i] for i in sols.problem_id]) if len(sols) else np.zeros((0, problem.param_dim))
    if x.shape[1] != problem.x_dim or p.shape[1] != problem.param_dim:
        raise DataError(
            f"{data_dir}/solutions.parquet: solutions of dimension {x.shape[1]} / parameters {p.shape[1]}, but "
            f"{problem.name} with these options has x_dim {problem.x_dim} / param_dim {problem.param_dim}"
        )
    bad = ~(np.isfinite(x).all(1) & np.isfinite(p).all(1))
    if bad.any():
        row, pid = int(np.flatnonzero(bad)[0]), sols.problem_id.iloc[int(np.flatnonzero(bad)[0])]
        where = (
            f"solutions.parquet: x of row {sols.index[row]} (problem_id {pid}, split {split})"
            if not np.isfinite(x[row]).all()
            else f"problems.parquet: the parameters of problem_id {pid} (split {split})"
        )
        raise DataError(f"{data_dir}/{where}: non-finite numbers ({int(bad.sum())} such {split} solutions)")
    return x, p, sols.problem_id.to_numpy()


def near_best_solutions(sols: pd.DataFrame, gap: float, *, where) -> pd.DataFrame:
    """The rows of solutions.parquet whose objective is within the relative `gap` (>= 0) of their instance's best."""
    if not (gap >= 0 and np.isfinite(gap)):
        raise ValueError(f"near_best must be a finite number >= 0, got {gap}")
    if "objective" not in sols.columns:
        raise DataError(f"{where}: no objective column, which near-best training data needs")
    best = sols.groupby("problem_id").objective.transform("min")
    return sols[sols.objective <= best + gap * best.abs()]


NORMALISATIONS = ("box", "standard")
STD_FLOOR = 1e-3  # the standard normaliser's std is floored at this fraction of the box width


def normalisation_from(problem: Problem, data_dir: Path, *, kind: str = "box") -> Normaliser:
    """The normaliser of a problem's data, fitted on the train split only.

    The physical box has t_f in [the training data minimum (floored to 0.01), tf_filter] and controls in [-1, 1]
    (spec §1). kind="box" maps that box to [-1, 1]; kind="standard" maps x to (x - mean) / std per component,
    mean and std (ddof 0) of the training solutions, std floored at STD_FLOOR times the box width, with the box
    kept as box_lo, box_hi (the clip box of sampling, the loss and projection).

    Args:
        problem: the problem; data_dir: its generate output; kind: "box" or "standard".
    Returns:
        Normaliser (x_lo, x_hi = mean -+ std for "standard").
    Raises:
        ValueError: an unknown kind.  RuntimeError: no training solutions.
    """
    if kind not in NORMALISATIONS:
        raise ValueError(f"unknown normalisation {kind!r}; expected one of {NORMALISATIONS}")
    x, _, _ = load_split(problem, data_dir, "train")
    if not len(x):
        raise RuntimeError(f"no training solutions in {data_dir}: cannot fix the normalisation")
    tf_lo = float(np.floor(x[:, 0].min() * 100) / 100)
    box = problem.normaliser(min(tf_lo, problem.tf_filter - 0.1))
    if kind == "box":
        return box
    mean = x.mean(0)
    std = np.maximum(x.std(0), STD_FLOOR * (box.x_hi - box.x_lo))
    return Normaliser(mean - std, mean + std, box.y_lo, box.y_hi, box_lo=box.x_lo, box_hi=box.x_hi)
