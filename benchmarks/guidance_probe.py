"""Probe of violation guidance (diffusion.guidance) and its combination with terminal projection, on val problems.

For each trained model of the DVC workspace (`models/<problem>/<arm>-<seed>.pt`) it samples the first n val
problems once unguided and once per guidance setting (last_steps, scale, max_move), all with the same generator
seed, so guided and unguided samples share their noise and are paired; then projects each set with 0 and the given
Adam steps (trajdiff.online.projection).
One JSON line per (model, guidance, projection steps): feasible per mille, V mean,
q25 and median, the median t_f of the feasible samples (the objective before any NLP solve), how far the guided
samples moved from the unguided ones, and the wall times per sample of sampling (guided and unguided, measured in
one run), guidance's extra cost as a ratio, and projection. A probe decides, so it reads val only (spec §6).

    .venv/bin/python benchmarks/guidance_probe.py --problem twocar --models constrained-0 vanilla-0 \
        --last-steps 20 50 --scale 0.5 1 2 --project-steps 0 100 300 --threads 2
"""

import argparse
import itertools
import time

import numpy as np
import torch
from probe_rows import (  # benchmarks/probe_rows.py (scripts run from benchmarks/ on sys.path)
    add_model_probe_args,
    emit,
    probe_workspace,
    val_problems,
    workspace_model,
)

from trajdiff.modeling.sampler import model_samples
from trajdiff.online.projection import project
from trajdiff.problems import FEASIBLE_TOL


def stats(x: np.ndarray, v: np.ndarray) -> dict:
    """Table 1 statistics of samples x [M, D] with violations v [M], and the median t_f of the feasible ones."""
    feasible = v < FEASIBLE_TOL
    return {
        "feasible_permille": 1000 * float(feasible.mean()),
        "v_mean": float(v.mean()),
        "v_q25": float(np.quantile(v, 0.25)),
        "v_median": float(np.median(v)),
        "tf_median_feasible": float(np.median(x[feasible, 0])) if feasible.any() else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_probe_args(ap, problem="tabletop", threads=1)
    ap.add_argument("--last-steps", nargs="+", type=int, default=[20, 50], help="guided final reverse steps k")
    ap.add_argument("--scale", nargs="+", type=float, default=[1.0], help="move rms in units of the step's sigma")
    ap.add_argument("--max-move", nargs="+", type=float, default=[0.05], help="per-component move bound per step")
    ap.add_argument("--project-steps", nargs="+", type=int, default=[0, 300], help="Adam steps after sampling")
    ap.add_argument("--project-lr", type=float, default=None, help="default: the params' projection.lr")
    ap.add_argument("--n-problems", type=int, help="val problems (default: sample_sizes.P.n_val_problems)")
    ap.add_argument("--n-samples", type=int, help="samples per problem (default: sample_sizes.P.n_val_samples)")
    ap.add_argument("--seed", type=int, default=0, help="generator seed of the sampling noise")
    args = ap.parse_args()
    params, problem = probe_workspace(args)
    sp = params.sample_sizes[args.problem]
    n_problems, n_samples = args.n_problems or sp.n_val_problems, args.n_samples or sp.n_val_samples
    lr = args.project_lr or params.projection.lr
    ids, p = val_problems(params, problem, n_problems, user="guidance_probe")
    pr = np.repeat(p, n_samples, 0)
    settings = [None] + [
        {"last_steps": k, "scale": s, "max_move": m}
        for k, s, m in itertools.product(args.last_steps, args.scale, args.max_move)
    ]
    for name in args.models:
        model, schedule, norm, config = workspace_model(problem, name, use_ema=params.sampling.use_ema)
        raw_x, raw_s = None, None
        for guide in settings:
            t0 = time.perf_counter()
            x, per_sample = model_samples(
                problem,
                model,
                schedule,
                norm,
                p,
                n_samples=n_samples,
                prediction=config["model"]["prediction"],
                cfg=params.sampling,
                generator=torch.Generator().manual_seed(args.seed),
                progress=False,
                guide=guide,
            )
            if guide is None:
                raw_x, raw_s = x, per_sample
            dz = norm.x_to_unit(x) - norm.x_to_unit(raw_x)
            moved = {
                "tf_rel_change_mean": float(np.mean(np.abs(x[:, 0] - raw_x[:, 0]) / raw_x[:, 0])),
                "control_rms_change": float(np.sqrt(np.mean(dz[:, 1:] ** 2))),
            }
            for steps in args.project_steps:
                res = project(
                    problem,
                    norm,
                    x,
                    pr,
                    steps=steps,
                    lr=lr,
                    batch_size=params.projection.batch_size,
                    precision=params.projection.for_problem(args.problem).precision,
                )
                row = {
                    "problem": args.problem,
                    "split": "val",
                    "model": name,
                    "guide": guide,
                    "project_steps": steps,
                    "project_lr": lr,
                    "n": len(x),
                    **stats(res.x, res.violation),
                    **moved,
                    "sampling_s_per_sample": per_sample,
                    "unguided_sampling_s_per_sample": raw_s,
                    "guidance_extra_cost_ratio": per_sample / raw_s - 1.0,
                    "projection_s_per_sample": res.wall_s / len(x),
                    "wall_s": time.perf_counter() - t0,
                    "threads": args.threads,
                }
                emit(row, args.out)


if __name__ == "__main__":
    main()
