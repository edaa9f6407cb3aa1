"""Probe of the reverse process (DDPM-K against deterministic DDIM over fewer steps) for raw samples, on val problems.

For each trained model of the DVC workspace (`models/<problem>/<arm>-<seed>.pt`) it draws the pipeline's val samples
(sample_sizes.P.n_val_problems x n_val_samples, the sample stage's val noise stream, the params' CFG weight and
precision; the EMA weights, or with --weights raw the last optimiser step's) with each sampler setting and prints
one JSON line per (model, weights, setting): feasible per mille, V mean, q25 and median, and the wall time per
sample, measured in one run. Raw samples only: no guidance, no projection. A probe decides, so it reads val only
(spec §6).

    .venv/bin/python benchmarks/sampler_probe.py --problem twocar --models constrained-0 vanilla-0 \
        --settings ddpm ddim:50 ddim:100 ddim:250 --threads 2
"""

import argparse
import itertools

import numpy as np
import torch
from probe_rows import (  # benchmarks/probe_rows.py (scripts run from benchmarks/ on sys.path)
    add_model_probe_args,
    emit,
    probe_workspace,
    val_problems,
    workspace_model,
)

from trajdiff.modeling.sampler import model_samples, noise_stream
from trajdiff.problems import FEASIBLE_TOL


def parse_setting(text: str) -> dict:
    """'ddpm' -> {sampler: ddpm}; 'ddim:50' -> {sampler: ddim, ddim_steps: 50}."""
    name, _, steps = text.partition(":")
    if name == "ddpm" and not steps:
        return {"sampler": "ddpm"}
    if name == "ddim" and steps.isdigit() and int(steps) >= 1:
        return {"sampler": "ddim", "ddim_steps": int(steps)}
    raise argparse.ArgumentTypeError(f"a setting is 'ddpm' or 'ddim:<steps>', got {text!r}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_probe_args(ap, problem="twocar", threads=2)
    ap.add_argument("--settings", nargs="+", type=parse_setting, default=[{"sampler": "ddpm"}])
    ap.add_argument("--weights", nargs="+", choices=["ema", "raw"], default=["ema"], help="EMA or raw weights")
    args = ap.parse_args()
    params, problem = probe_workspace(args)
    sp, cfg = params.sample_sizes[args.problem], params.sampling
    ids, p = val_problems(params, problem, sp.n_val_problems, user="sampler_probe")
    pr = torch.as_tensor(np.repeat(p, sp.n_val_samples, 0))
    for name, weights in itertools.product(args.models, args.weights):
        model, schedule, norm, config = workspace_model(problem, name, use_ema=weights == "ema")
        seed = int(name.rsplit("-", 1)[1])
        for setting in args.settings:
            x, per_sample = model_samples(
                problem,
                model,
                schedule,
                norm,
                p,
                n_samples=sp.n_val_samples,
                prediction=config["model"]["prediction"],
                cfg=cfg.model_copy(update=setting),
                generator=noise_stream(cfg.seed, seed, "val"),  # the sample stage's val stream
                progress=False,
            )
            with torch.no_grad():
                v = problem.violation(torch.as_tensor(x), pr).numpy()
            emit(
                {
                    "problem": args.problem,
                    "split": "val",
                    "model": name,
                    "weights": weights,
                    **setting,
                    "cfg_weight": cfg.guidance[args.problem],
                    "precision": cfg.precision,
                    "n": len(v),
                    "feasible_permille": 1000 * float((v < FEASIBLE_TOL).mean()),
                    "v_mean": float(v.mean()),
                    "v_q25": float(np.quantile(v, 0.25)),
                    "v_median": float(np.median(v)),
                    "s_per_sample": per_sample,
                    "threads": args.threads,
                },
                args.out,
            )


if __name__ == "__main__":
    main()
