"""Probe of the sampling precision (fp32 against bf16 autocast of the denoiser) and of the CFG weight, on val problems.

For each trained model of the DVC workspace (`models/<problem>/<arm>-<seed>.pt`) it draws the pipeline's val samples
(sample_sizes.P.n_val_problems x n_val_samples, the sample stage's val noise stream) at each precision and CFG
weight w, the raw and the violation-guided arm from one pass (sampler.model_sample_pair), all from the same
generator seed, and prints one JSON line per (model, w, precision, arm): feasible per mille, V mean, q25 and median,
the wall time per sample and its ratio to fp32's at the same w, measured in one run. bf16 runs the network only
under autocast (diffusion.precision); the reverse step, V and its gradient stay fp32/fp64. On a CPU with AMX the
bf16 matmuls are several times faster. A probe decides, so it reads val only (spec §6).

    .venv/bin/python benchmarks/precision_probe.py --problem twocar --models constrained-0 vanilla-0 --threads 2
    .venv/bin/python benchmarks/precision_probe.py --problem twocar --precisions bf16 --cfg-weights 0 0.5 1 2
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

from trajdiff.modeling.sampler import model_sample_pair, noise_stream
from trajdiff.problems import FEASIBLE_TOL


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_probe_args(ap, problem="tabletop", threads=2)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    ap.add_argument("--cfg-weights", nargs="+", type=float, help="CFG weights w (default: sampling.guidance.P)")
    ap.add_argument("--n-problems", type=int, help="val problems (default: sample_sizes.P.n_val_problems)")
    ap.add_argument("--n-samples", type=int, help="samples per problem (default: sample_sizes.P.n_val_samples)")
    args = ap.parse_args()
    params, problem = probe_workspace(args)
    sp, cfg = params.sample_sizes[args.problem], params.sampling
    n_problems, n_samples = args.n_problems or sp.n_val_problems, args.n_samples or sp.n_val_samples
    ids, p = val_problems(params, problem, n_problems, user="precision_probe")
    pr = torch.as_tensor(np.repeat(p, n_samples, 0))
    for name in args.models:
        model, schedule, norm, config = workspace_model(problem, name, use_ema=cfg.use_ema)
        seed, fp32_s = int(name.rsplit("-", 1)[1]), {}  # fp32_s[w]: fp32's time per sample at w
        for w, precision in itertools.product(args.cfg_weights or [cfg.guidance[args.problem]], args.precisions):
            x, x_guided, per_sample, extra = model_sample_pair(
                problem,
                model,
                schedule,
                norm,
                p,
                n_samples=n_samples,
                prediction=config["model"]["prediction"],
                cfg=cfg.model_copy(update={"precision": precision, "guidance": {**cfg.guidance, args.problem: w}}),
                generator=noise_stream(cfg.seed, seed, "val"),  # the sample stage's val stream
                guide=cfg.violation_guidance[args.problem].model_dump(),
                progress=False,
            )
            if precision == "fp32":
                fp32_s[w] = per_sample
            for arm, xs, s in (("raw", x, per_sample), ("guided", x_guided, per_sample + extra)):
                with torch.no_grad():
                    v = problem.violation(torch.as_tensor(xs), pr).numpy()
                row = {
                    "problem": args.problem,
                    "split": "val",
                    "model": name,
                    "cfg_weight": w,
                    "precision": precision,
                    "arm": arm,
                    "n": len(v),
                    "feasible_permille": 1000 * float((v < FEASIBLE_TOL).mean()),
                    "v_mean": float(v.mean()),
                    "v_q25": float(np.quantile(v, 0.25)),
                    "v_median": float(np.median(v)),
                    "s_per_sample": s,
                    "time_vs_fp32": s / fp32_s[w] if w in fp32_s and arm == "raw" else None,
                    "threads": args.threads,
                }
                emit(row, args.out)


if __name__ == "__main__":
    main()
