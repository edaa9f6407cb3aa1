"""Cost of the sampling-time projection against the sampling itself, measured in one run on the same threads.

Samples val problems from a trained model (the pipeline's sampler and params), projects the samples with the
params' projection, and prints one JSON line: both wall times per sample and their ratio (issue #11 asks for
at most 0.5), with the feasible ratio before and after. Val only (a probe decides, spec §6).

    .venv/bin/python benchmarks/projection_cost.py --problem tabletop --model constrained-0 --threads 1
"""

import argparse
import json
import time
from pathlib import Path

import pandas as pd
import torch

from trajdiff.dataset.splits import evaluation_problems
from trajdiff.infra.runtime import load_params
from trajdiff.modeling.models import load_trained
from trajdiff.modeling.sampler import model_samples
from trajdiff.online.projection import project
from trajdiff.problems import FEASIBLE_TOL, problem_from


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="tabletop")
    ap.add_argument("--model", default="constrained-0", help="models/<problem>/<model>.pt")
    ap.add_argument("--n-problems", type=int, default=50)
    ap.add_argument("--n-samples", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = load_params()
    problem = problem_from(params, args.problem)
    model, schedule, norm, config = load_trained(
        Path("models") / args.problem / f"{args.model}.pt", problem, use_ema=params.sampling.use_ema
    )
    data = Path("data") / args.problem
    _, p = evaluation_problems(
        problem,
        pd.read_parquet(data / "problems.parquet"),
        "val",
        args.n_problems,
        data_seed=params.generate[args.problem].seed,
        user="projection_cost",
    )
    t0 = time.perf_counter()
    x, _ = model_samples(
        problem,
        model,
        schedule,
        norm,
        p,
        n_samples=args.n_samples,
        prediction=config["model"]["prediction"],
        cfg=params.sampling,
        generator=torch.Generator().manual_seed(0),
        progress=False,
    )
    t_sample = (time.perf_counter() - t0) / len(x)
    pr = p.repeat(args.n_samples, 0)
    with torch.no_grad():
        v0 = problem.violation(torch.as_tensor(x), torch.as_tensor(pr)).numpy()
    cfg = params.projection.for_problem(args.problem)  # what the sample stage runs for this problem
    res = project(problem, norm, x, pr, **cfg.options())
    t_project = res.wall_s / len(x)
    print(
        json.dumps(
            {
                "problem": args.problem,
                "model": args.model,
                "n": len(x),
                "threads": args.threads,
                "steps": cfg.steps,
                "lr": cfg.lr,
                "precision": cfg.precision,
                "sampling_s_per_sample": t_sample,
                "projection_s_per_sample": t_project,
                "ratio": t_project / t_sample,
                "feasible_permille_raw": 1000 * float((v0 < FEASIBLE_TOL).mean()),
                "feasible_permille": 1000 * float((res.violation < FEASIBLE_TOL).mean()),
            }
        )
    )


if __name__ == "__main__":
    main()
