"""Warm-starting the NLP solver from sampled candidates (the paper's Table 2)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa

from trajdiff.dataset.generate import params_from_table
from trajdiff.infra.config import DEFAULT_SOLVER, SolverParams
from trajdiff.problems import FEASIBLE_TOL, Problem
from trajdiff.solving.parallel import SolverSpec, check_spec, solve_many


def pick_starts(samples: pd.DataFrame, *, n_problems: int, n_samples: int, order_seed: int) -> pd.DataFrame:
    """The first n_problems problems (by id) and the first n_samples samples of each, per method and seed,
    in a seeded random solve order over all methods (column solve_order), so that drift in the machine's
    load during the solves cannot favour one method.

    Returns:
        the selected rows sorted by solve_order (0, 1, ...): the order in which they are submitted.
    """
    ids = np.sort(samples.problem_id.unique())[:n_problems]
    sel = samples[samples.problem_id.isin(ids) & (samples.sample_idx < n_samples)]
    sel = sel.sort_values(["method", "model_seed", "problem_id", "sample_idx"]).reset_index(drop=True)
    order = np.random.default_rng(order_seed).permutation(len(sel))
    return sel.assign(solve_order=order.astype(np.int64)).sort_values("solve_order").reset_index(drop=True)


def best_known(attempts: pd.DataFrame) -> pd.Series:
    """Best feasible objective per problem from the generate stage's random starts."""
    ok = attempts[attempts.success & (attempts.violation < FEASIBLE_TOL)]
    return ok.groupby("problem_id").objective.min()


def menu_specs(problem: Problem, solver: SolverParams, names, *, max_iter: int) -> dict[str, SolverSpec]:
    """The SolverSpec of each named solver.settings entry, each built once here first.

    Raises:
        ValueError: a setting CasADi cannot build, naming solver.settings.<name> (before any solve).
    """
    specs = {}
    for name in dict.fromkeys(names):
        setting = solver.settings[name]
        specs[name] = SolverSpec.for_problem(
            problem, method=setting.method, max_iter=max_iter, options=setting.options, fallback=setting.fallback
        )
        check_spec(specs[name], f"solver.settings.{name}")
    return specs


def arm_solvers(problem: Problem, solver: SolverParams, chosen: dict[str, str], arms, *, max_iter: int):
    """Each arm's (setting name, SolverSpec) from the solver menu (menu_specs).

    Args:
        solver: params solver (its settings menu); chosen: warmstart.<problem>.solvers (arm -> setting name);
        arms: the arms of the table; max_iter: the solver's iteration limit (the data generator's).
    """
    names = {arm: chosen.get(arm, DEFAULT_SOLVER) for arm in arms}
    specs = menu_specs(problem, solver, names.values(), max_iter=max_iter)
    return {arm: (name, specs[name]) for arm, name in names.items()}


def warm_start(
    problem: Problem,
    solvers: SolverSpec | dict[str, tuple[str, SolverSpec]],
    starts: pd.DataFrame,
    problems: pd.DataFrame,
    sample_time: dict[tuple[str, int], float],
    reference: pd.Series,
    *,
    workers: int,
    progress: bool = True,
    cluster: str | None = None,
) -> pa.Table:
    """Solve every start; time = sampling time per sample + solver wall time (measured in the worker).

    Args:
        solvers: arm -> (setting name, spec) from arm_solvers; or one spec for every arm (setting name 'ipopt').
        starts: rows of samples.parquet (problem_id, method, model_seed, sample_idx, x, solve_order), solved in
            the order given (pick_starts: the interleaved solve order).
        problems: problems.parquet rows; sample_time: (method, seed) -> seconds per sample.
        reference: best known objective per problem_id (from the random-start data).
    Returns:
        warmstart.parquet: one row per start, converged = solver success and V < 1e-3.
    """
    p_by_id = dict(zip(problems.problem_id, params_from_table(problem, problems)))
    P = np.stack([p_by_id[i] for i in starts.problem_id])
    X0 = np.stack(starts.x.to_numpy())
    if isinstance(solvers, SolverSpec):
        solvers = {m: (DEFAULT_SOLVER, solvers) for m in starts.method.unique()}
    specs = [solvers[m][1] for m in starts.method]
    res = solve_many(
        specs, P, X0, workers=workers, desc=f"warmstart {problem.name}", progress=progress, cluster=cluster
    )
    x = np.stack([r.x for r in res])
    import torch  # here: the evaluate stage imports this module for its tables, and needs no torch

    with torch.no_grad():
        V = problem.violation(torch.as_tensor(np.nan_to_num(x)), torch.as_tensor(P)).numpy()
    V[~np.isfinite(x).all(1)] = np.nan
    converged = np.array([r.success for r in res]) & (V < FEASIBLE_TOL)
    obj = np.where(converged, x[:, 0], np.nan)
    ref = starts.problem_id.map(reference).to_numpy(float)
    best = np.fmin(ref, pd.Series(obj).groupby(starts.problem_id.to_numpy()).transform("min").to_numpy())
    t_sample = np.array([sample_time.get((m, int(s)), 0.0) for m, s in zip(starts.method, starts.model_seed)])
    return pa.table(
        {
            **{k: starts[k].to_numpy(np.int64) for k in ("problem_id", "model_seed", "sample_idx", "solve_order")},
            "method": starts.method.tolist(),
            "converged": converged,
            **_solve_columns(res, [solvers[m][0] for m in starts.method]),
            "sample_time_s": t_sample,
            "total_time_s": t_sample + np.array([r.wall_s for r in res]),
            "objective": obj,
            "violation": V,
            "best_known": best,
            "rel_objective": obj / best - 1.0,
        }
    )


def _solve_columns(res, settings: list[str]) -> dict:
    """warmstart.parquet's columns of how each solve went."""
    return {
        "status": [r.status for r in res],
        "solver": settings,
        "fallback": np.array([r.fallback for r in res]),
        "iterations": np.array([r.iterations for r in res], np.int64),
        "solve_cpu_s": np.array([r.cpu_s for r in res]),
        "solve_wall_s": np.array([r.wall_s for r in res]),
    }
