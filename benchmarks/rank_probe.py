"""Val probe of issue 24 item 4: draw more cheap candidates per instance, rank them, solve only the best few.

Per val instance and arm (Table 3's recipe of each arm: time_to_solution.prepare_arms, one model seed), on the
path `trajdiff solve` runs (online.draw_candidates -> refine): draw M candidates for that instance alone and refine
them, timed (`ready_s`); also the same at batch k (today's Table 3), timed only (the first-k rule solves the first
k of the M, an equivalent draw). Each of the M refined candidates is then solved once, in this process, with the
arm's solver (warmstart.<problem>.solvers), and its wall time kept.
A rule picks which candidates an instance solves:

- `first-k`: the first k candidates (Table 3 today: k drawn, all solved);
- `rank-r@pen`: the r lowest of score = t_f + pen * V (t_f = x[0], V after the refinement) among the M.

Each rule's solves are scheduled on `--workers` solver processes in its order (a free worker takes the next
candidate), from the measured solve times; its time to within 1 % of the best known objective (the data
generator's best, or any solve of this probe) is ready_s + the end of the first such solve. One JSON line per
(arm, rule): the share of instances within 1 %, the median time to it (inf: never), solves per instance.

Rule, written before the first run: for each arm, the ranked rule with the lowest median time to within 1 %
replaces first-k when that median is at least 10 % lower and its within-1 % share is at most 2 points lower.

    .venv/bin/python benchmarks/rank_probe.py --problem tabletop --n-problems 60 --m 16 --k 4 --keep 1 2 \
        --penalties 1 10 100 --arms uniform_proj nearest_proj constrained_proj
"""

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from probe_rows import emit, val_problems  # benchmarks/probe_rows.py (scripts run from benchmarks/ on sys.path)

from trajdiff.arms import get_arm, root
from trajdiff.dataset.generate import load_split
from trajdiff.evaluation.time_to_solution import draw_seed, prepare_arms
from trajdiff.evaluation.warmstart import arm_solvers, best_known
from trajdiff.infra.machine import cpu_info, isa_level
from trajdiff.infra.runtime import load_params, set_threads
from trajdiff.modeling.models import load_normaliser
from trajdiff.modeling.sampler import retrieval_index
from trajdiff.online.instance import candidate_violation, draw_candidates, refine
from trajdiff.problems import FEASIBLE_TOL, problem_from

NEAR = 0.01


def ready(problem, p, arm, n: int, seed: int):
    """The arm's n refined candidates of instance p [P], the seconds to them, and their V [n]."""
    t0 = time.perf_counter()
    x, norm, _ = draw_candidates(problem, p, arm.sources[min(arm.sources)], n, seed, arm.sampling)
    proj = refine(problem, norm, p, x, arm.projection)
    ready_s = time.perf_counter() - t0
    return (x if proj is None else proj.x), ready_s, candidate_violation(problem, p, x, proj)


def schedule_end(solve_s: np.ndarray, workers: int) -> np.ndarray:
    """End times of solves taken in order by `workers` processes, each the next one as soon as it is free."""
    free, ends = np.zeros(workers), np.empty(len(solve_s))
    for i, s in enumerate(solve_s):
        w = int(np.argmin(free))
        free[w] += s
        ends[i] = free[w]
    return ends


def rule_time(order: np.ndarray, solve_s, gap, ready_s: float, workers: int) -> float:
    """ready_s + the end of the first solve within NEAR of the best, solving `order` on `workers` (inf: none)."""
    ends = ready_s + schedule_end(solve_s[order], workers)
    near = gap[order] <= NEAR
    return float(ends[near].min()) if near.any() else np.inf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="tabletop")
    ap.add_argument("--n-problems", type=int, default=60)
    ap.add_argument("--m", type=int, default=16, help="candidates drawn and refined per instance for ranking")
    ap.add_argument("--k", type=int, default=4, help="Table 3's k: the first-k rule")
    ap.add_argument("--keep", nargs="+", type=int, default=[1, 2], help="r: candidates a ranked rule solves")
    ap.add_argument("--penalties", nargs="+", type=float, default=[1.0, 10.0, 100.0])
    ap.add_argument("--arms", nargs="+", default=["uniform_proj", "nearest_proj", "constrained_proj"])
    ap.add_argument("--seed", type=int, default=0, help="the model seed of a learned arm")
    ap.add_argument("--steps", type=int, help="the learned arms' sampler steps (default: time_to_solution's)")
    ap.add_argument("--workers", type=int, default=2, help="solver processes the rules are scheduled on")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out")
    args = ap.parse_args()
    set_threads(args.threads)
    params = load_params()
    params = params.model_copy(update={"seeds": [args.seed]})
    if args.steps:
        tts = dict(params.time_to_solution)
        tts[args.problem] = tts[args.problem].model_copy(update={"steps": args.steps})
        params = params.model_copy(update={"time_to_solution": tts})
    problem, data = problem_from(params, args.problem), Path("data") / args.problem
    ids, P = val_problems(params, problem, args.n_problems, user="rank_probe")
    norm = load_normaliser(data, problem)
    retrieval = any(get_arm(root(a)).reads_training_data for a in args.arms)
    index = retrieval_index(problem, norm, *load_split(problem, data, "train")) if retrieval else None
    solvers = arm_solvers(problem, params.solver, params.warmstart[args.problem].solvers, args.arms,
                          max_iter=params.generate[args.problem].max_iter)  # fmt: skip
    arms = prepare_arms(problem, params, args.arms, solvers, norm=norm, index=index,
                        model_dir=Path("models") / args.problem, k=args.m)  # fmt: skip
    df = solve_all(problem, arms, ids, P, args, sampling_seed=params.sampling.seed)
    ref = best_known(pd.read_parquet(data / "attempts.parquet"))
    best = np.fmin(df.pid.map(ref).to_numpy(float), df.groupby("pid").objective.transform("min").to_numpy(float))
    df["gap"] = np.where(df.objective.notna(), (df.objective - best) / np.abs(best), np.inf)
    score_rules(df, args)


def solve_all(problem, arms: dict, ids, P, args, *, sampling_seed: int) -> pd.DataFrame:
    """Every arm's M refined candidates of every instance, each solved once: one row per candidate."""
    built = {arm.spec: arm.spec.build() for arm in arms.values()}
    rows = []
    for j, (pid, p) in enumerate(zip(ids, P)):
        for name in np.random.default_rng(j).permutation(list(arms)):  # the arms' order drawn per instance
            arm, seed = arms[name], draw_seed(sampling_seed, args.seed, pid)
            _, ready_k, _ = ready(problem, p, arm, args.k, seed)
            x, ready_m, v = ready(problem, p, arm, args.m, seed)
            for i, xi in enumerate(x):
                r = built[arm.spec].solve(p, xi)
                with torch.no_grad():
                    vi = float(problem.violation(torch.as_tensor(r.x[None]), torch.as_tensor(p[None])))
                ok = bool(r.success and vi < FEASIBLE_TOL)
                rows.append(
                    dict(pid=int(pid), arm=name, i=i, tf=float(x[i, 0]), v=float(v[i]), solve_s=r.wall_s,
                         objective=float(r.x[0]) if ok else np.nan, ready_k=ready_k, ready_m=ready_m)
                )  # fmt: skip
        print(f"# {j + 1}/{len(ids)} instances", flush=True)
    return pd.DataFrame(rows)


def score_rules(df: pd.DataFrame, args) -> None:
    """One JSON line per (arm, rule): within-1 % share, median time to it, solves per instance, the timings."""
    rules = [(f"first-{args.k}", None, args.k)]
    rules += [(f"rank-{r}@{pen:g}", pen, r) for r in args.keep for pen in args.penalties]
    machine = {"cpu": cpu_info()["cpu"], "isa": isa_level()}
    for name, g in df.groupby("arm", sort=False):
        for rule, pen, r in rules:
            times, solves = [], 0
            for _, inst in g.groupby("pid"):
                inst = inst.sort_values("i")
                if pen is None:
                    order, ready_s = np.arange(min(r, len(inst))), inst.ready_k.iloc[0]
                else:
                    score = inst.tf.to_numpy() + pen * inst.v.to_numpy()
                    order, ready_s = np.argsort(score, kind="stable")[:r], inst.ready_m.iloc[0]
                solves += len(order)
                times.append(rule_time(order, inst.solve_s.to_numpy(), inst.gap.to_numpy(), ready_s, args.workers))
            t = np.asarray(times)
            row = dict(problem=args.problem, arm=name, rule=rule, n=len(t), m=args.m, steps=args.steps)
            row.update(within_1pct=float(np.isfinite(t).mean()), median_t_within_1pct_s=float(np.median(t)))
            row.update(candidate_within_1pct=float((g[g.i < args.k].gap <= NEAR).mean()))  # one solve reaches it
            row.update(solves_per_instance=solves / len(t), ready_k_ms=1e3 * float(g.ready_k.median()))
            row.update(ready_m_ms=1e3 * float(g.ready_m.median()), solve_ms=1e3 * float(g.solve_s.median()))
            emit({**row, **machine}, args.out)


if __name__ == "__main__":
    main()
