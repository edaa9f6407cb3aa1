"""DVC stage `warmstart`: feed sampled candidates to the NLP solver and time the solves (paper Table 2)."""

import argparse
from pathlib import Path

import pandas as pd

from trajdiff.arms import present, sample_files
from trajdiff.evaluation.warmstart import arm_solvers, best_known, pick_starts, warm_start
from trajdiff.infra.io import problem_columns, read_json, read_parquet, write_json, write_parquet
from trajdiff.infra.runtime import cluster_address, load_params, run_stage, setup_logging
from trajdiff.infra.tracking import stage_run
from trajdiff.problems import problem_from

SPLIT = "test"  # Table 2 is a reported result: test problems only


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    problem, wp = problem_from(params, args.problem), params.warmstart[args.problem]
    data, samples_dir = Path("data") / args.problem, Path("samples") / SPLIT / args.problem
    timing_dir = Path("metrics/sample") / SPLIT / args.problem
    arms = [a for a in present(params.variants) if wp.arms is None or a in wp.arms]  # the arms of Table 2
    files = sample_files(arms, params.seeds)
    extra = ["raw_violation", "projection_steps"]  # the refine arms' own columns
    samples = pd.concat(
        [read_parquet(samples_dir / f"{f}.parquet").drop(columns=extra, errors="ignore") for f in files],
        ignore_index=True,
    )
    # every input read and checked before the solves and any output (a bad file: one line naming it and its stage)
    problems = read_parquet(data / "problems.parquet", required=problem_columns(problem))
    reference = best_known(read_parquet(data / "attempts.parquet"))
    starts = pick_starts(samples, n_problems=wp.n_problems, n_samples=wp.n_samples, order_seed=wp.order_seed)
    sample_time = {}  # (arm, seed) -> seconds per candidate: sampling, plus the projection of a refine arm
    for f in files:
        arm, _, seed = f.partition("-")
        per_sample = read_json(timing_dir / f"{f}.json")["sample_time_per_sample_s"]
        for s in [int(seed)] if seed else params.seeds:
            sample_time[(arm, s)] = per_sample
    max_iter = params.generate[args.problem].max_iter
    solvers = arm_solvers(problem, params.solver, wp.solvers, arms, max_iter=max_iter)
    stage_params = {"warmstart": wp.model_dump(), "solver": params.solver.model_dump()}
    inputs = [data / "problems.parquet", data / "attempts.parquet", samples_dir, timing_dir]
    with stage_run(
        "warmstart", profile=params.profile, params=stage_params, problem=args.problem, inputs=inputs
    ) as run:
        table = warm_start(
            problem,
            solvers,
            starts,
            problems,
            sample_time,
            reference,
            workers=params.solver.workers,
            cluster=cluster_address(),
        )
        out = Path("tables") / SPLIT / args.problem / "warmstart.parquet"
        write_parquet(table, out)
        df = table.to_pandas()
        metrics = {}  # the declared metric: two numbers per method (the report has the rest)
        for method, grp in df.groupby("method"):
            ok = grp[grp.converged]
            metrics[method] = {
                "converged_rate": float(grp.converged.mean()),
                "median_total_time_s": float(ok.total_time_s.median()) if len(ok) else None,
            }
        write_json(metrics, Path("metrics/warmstart") / f"{args.problem}.json")
        run.log_metrics(metrics)


if __name__ == "__main__":
    run_stage(main)
