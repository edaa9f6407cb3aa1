"""Probe of the warm-start solver menu (params solver.settings) on val: which setting each arm should use.

For every arm and every setting of the menu it solves the same val candidates, all (arm, setting, candidate)
solves in one seeded random order (so drift in the machine's load is shared), and prints one JSON line per
(arm, setting): converged rate, median solve wall time and IPOPT iterations, the rate of solves within 1 % of the
best objective this probe found for the problem, and `s_per_near_best`: total solve seconds divided by the solves
within 1 % (the expected solve time per near-best solution when candidates are solved one after another). The
setting with the lowest s_per_near_best is the arm's choice (line "choice") when it is at least MARGIN (10 %)
below IPOPT defaults' (`ipopt`), else `ipopt` stays; the choice goes to params `warmstart.<problem>.solvers`.
A probe decides, so it reads val only (spec §6); the CPU is named in every line.

The uniform and uniform_proj arms are drawn here (the sample stage's val stream of model seed 0, the profile's
projection); other arms are read from the workspace's val samples, samples/val/<problem>/<file>.parquet.

    .venv/bin/python benchmarks/solver_menu.py --problem tabletop --n-problems 60 --k 5 \
        --settings ipopt ipopt_warm ipopt_mu3 --arms uniform uniform_proj constrained_proj-0
"""

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from probe_rows import emit  # benchmarks/probe_rows.py (scripts run from benchmarks/ on sys.path)

from trajdiff.dataset.splits import evaluation_problems
from trajdiff.evaluation.warmstart import menu_specs
from trajdiff.infra.machine import cpu_info, isa_level
from trajdiff.infra.runtime import load_params, set_threads
from trajdiff.modeling.sampler import noise_stream, uniform_samples
from trajdiff.online.projection import project
from trajdiff.problems import FEASIBLE_TOL, problem_from
from trajdiff.solving.parallel import solve_many

NEAR = 0.01  # relative gap of a near-best solve
MARGIN = 0.10  # a setting replaces IPOPT defaults only when its s_per_near_best is this much lower (timing noise)


def candidates(params, problem, norm, arm: str, ids: np.ndarray, p: np.ndarray, k: int) -> np.ndarray:
    """k candidates per val problem (ids [n], p [n, P]), [n * k, D] physical, problem-major."""
    n = len(p)
    if arm in ("uniform", "uniform_proj"):
        x = uniform_samples(problem, norm, n, k, noise_stream(params.sampling.seed, 0, "val"))
        if arm == "uniform":
            return x
        proj = params.projection.for_problem(problem.name)
        res = project(problem, norm, x, np.repeat(p, k, 0), steps=proj.steps, lr=proj.lr, precision=proj.precision)
        return res.x
    df = pd.read_parquet(Path("samples/val") / problem.name / f"{arm}.parquet")
    if "model_seed" in df and df.model_seed.nunique() > 1:  # a baseline's file: one identical block per seed
        df = df[df.model_seed == df.model_seed.min()]
    df = df[df.problem_id.isin(ids) & (df.sample_idx < k)].sort_values(["problem_id", "sample_idx"])
    if len(df) != n * k:
        raise SystemExit(f"{arm}: samples/val/{problem.name}/{arm}.parquet has {len(df)} of {n * k} candidates")
    return np.stack(df.x.to_numpy())


def generator_best(problem, ids: np.ndarray) -> dict[int, float]:
    """The data generator's best feasible objective of those val problems it solved (data/<problem>), else {}."""
    path = Path("data") / problem.name / "attempts.parquet"
    if not path.exists():
        return {}
    from trajdiff.evaluation.warmstart import best_known

    best = best_known(pd.read_parquet(path))
    return {int(i): float(best[i]) for i in ids if i in best.index}


def normaliser_of(problem):
    """The data's normaliser when the workspace has data/<problem>, else the problem's default box (said so)."""
    data = Path("data") / problem.name
    if data.exists():
        from trajdiff.dataset.generate import normalisation_from

        return normalisation_from(problem, data)
    print(f"# no {data}: the uniform draws use the problem's default box (t_f from tf_guess)", flush=True)
    return problem.normaliser()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="tabletop")
    ap.add_argument("--n-problems", type=int, default=60)
    ap.add_argument("--k", type=int, default=5, help="candidates per problem and arm")
    ap.add_argument("--arms", nargs="+", default=["uniform", "uniform_proj"])
    ap.add_argument("--settings", nargs="+", help="solver.settings names (default: the whole menu)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="seed of the solve order")
    ap.add_argument("--out", help="append the JSON lines to this file")
    args = ap.parse_args()
    params = load_params()
    set_threads(1)
    problem = problem_from(params, args.problem)
    settings = args.settings or list(params.solver.settings)
    max_iter = params.generate[args.problem].max_iter
    specs = menu_specs(problem, params.solver, settings, max_iter=max_iter)
    ids, p = evaluation_problems(
        problem, None, "val", args.n_problems, data_seed=params.generate[args.problem].seed, user="solver_menu"
    )
    norm = normaliser_of(problem)
    cand = {arm: candidates(params, problem, norm, arm, ids, p, args.k) for arm in args.arms}
    rows = [(a, s, i) for a in args.arms for s in settings for i in range(len(p) * args.k)]
    order = np.random.default_rng(args.seed).permutation(len(rows))
    tasks = [rows[j] for j in order]
    t0 = time.perf_counter()
    res = solve_many(
        [specs[s] for _, s, _ in tasks],
        np.stack([p[i // args.k] for _, _, i in tasks]),
        np.stack([cand[a][i] for a, _, i in tasks]),
        workers=args.workers,
        desc=f"solver menu {args.problem}",
    )
    wall = time.perf_counter() - t0
    x = np.stack([np.nan_to_num(r.x) for r in res])
    with torch.no_grad():
        V = problem.violation(torch.as_tensor(x), torch.as_tensor(np.stack([p[i // args.k] for _, _, i in tasks])))
    df = pd.DataFrame(
        {
            "arm": [a for a, _, _ in tasks],
            "setting": [s for _, s, _ in tasks],
            "problem": [i // args.k for _, _, i in tasks],
            "converged": [r.success for r in res] & (V.numpy() < FEASIBLE_TOL),
            "objective": [r.x[0] for r in res],
            "wall_s": [r.wall_s for r in res],
            "iterations": [r.iterations for r in res],
            "fallback": [r.fallback for r in res],
        }
    )
    best = df[df.converged].groupby("problem").objective.min()
    for i, ref in generator_best(problem, ids).items():  # the generator's random starts count as found too
        j = int(np.flatnonzero(ids == i)[0])
        best[j] = min(best.get(j, np.inf), ref)
    df["near"] = df.converged & (df.objective <= df.problem.map(best) * (1 + NEAR))
    machine = {"cpu": cpu_info()["cpu"], "isa": isa_level(), "workers": args.workers}
    summary = []
    for arm, setting in [(a, s) for a in args.arms for s in settings]:
        g = df[(df.arm == arm) & (df.setting == setting)]
        row = {
            "problem": args.problem,
            "arm": arm,
            "setting": setting,
            "n_solves": len(g),
            "converged_rate": round(float(g.converged.mean()), 4),
            "near_best_rate": round(float(g.near.mean()), 4),
            "median_wall_ms": round(1e3 * float(g.wall_s.median()), 3),
            "median_iterations": float(g.iterations.median()),
            "fallback_rate": round(float(g.fallback.mean()), 4),
            "s_per_near_best": round(float(g.wall_s.sum() / max(g.near.sum(), 1)), 5),
            **machine,
        }
        summary.append(row)
        emit(row, args.out)
    for arm in args.arms:
        mine = [r for r in summary if r["arm"] == arm]
        pick = min(mine, key=lambda r: r["s_per_near_best"])
        default = next((r for r in mine if r["setting"] == "ipopt"), None)
        if default is not None and pick["s_per_near_best"] > (1 - MARGIN) * default["s_per_near_best"]:
            pick = default
        emit(
            {
                "choice": arm,
                "problem": args.problem,
                "setting": pick["setting"],
                "probe_wall_s": round(wall, 1),
                **machine,
            },
            args.out,
        )


if __name__ == "__main__":
    main()
