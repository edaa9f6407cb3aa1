"""DVC stage `generate`: solve a problem's train/val/test instances from many random starts."""

import argparse
from pathlib import Path

from trajdiff.dataset.generate import generate, normalisation_from
from trajdiff.infra.io import write_json, write_parquet
from trajdiff.infra.runtime import cluster_address, load_params, run_stage, setup_logging
from trajdiff.infra.tracking import stage_run
from trajdiff.problems import problem_from
from trajdiff.solving.parallel import solver_spec


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    problem, gen = problem_from(params, args.problem), params.generate[args.problem]
    out = Path("data") / args.problem
    stage_params = {
        "problem": params.problem[args.problem].model_dump(),
        "generate": gen.model_dump(),
        "solver": params.solver.model_dump(),
    }
    with stage_run("generate", profile=params.profile, params=stage_params, problem=args.problem) as run:
        metrics, timings = generate(
            problem,
            solver_spec(params, args.problem, tie_break=gen.tie_break),
            out,
            workers=params.solver.workers,
            cluster=cluster_address(),
            **gen.model_dump(exclude={"max_iter", "tie_break", "normalisation"}),
        )
        write_json(normalisation_from(problem, out, kind=gen.normalisation).to_dict(), out / "normalisation.json")
        write_json(metrics, Path("metrics/generate") / f"{args.problem}.json")
        write_parquet(timings, Path("metrics/generate") / f"{args.problem}_timings.parquet")
        run.log_metrics(metrics)
        run.log_artifact(Path("metrics/generate") / f"{args.problem}.json")


if __name__ == "__main__":
    run_stage(main)
