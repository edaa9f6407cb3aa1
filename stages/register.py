"""DVC stage `register`: a trained model into the MLflow Model Registry as a pyfunc.

Registered as trajdiff-<problem>-<variant>, alias seed-<seed>.
"""

import argparse
from pathlib import Path

from trajdiff.arms import ARMS
from trajdiff.generate import SPLIT_OFFSETS
from trajdiff.io import write_json
from trajdiff.runtime import load_params, problem_from, run_stage, setup_logging
from trajdiff.tracking import register_model, stage_run


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--variant", required=True, choices=[a for a, arm in ARMS.items() if arm.trained])
    ap.add_argument("--seed", required=True, type=int)
    args = ap.parse_args()
    params = load_params()
    problem = problem_from(params, args.problem)
    model_file = Path("models") / args.problem / f"{args.variant}-{args.seed}.pt"
    _, example = problem.sample_instances(2, params.generate[args.problem].seed + SPLIT_OFFSETS["val"])
    with stage_run(
        "register",
        profile=params.profile,
        params={"model_file": str(model_file)},
        problem=args.problem,
        variant=args.variant,
        seed=args.seed,
        inputs=[model_file],
    ) as run:
        info = register_model(
            run,
            model_file,
            name=f"trajdiff-{args.problem}-{args.variant}",
            alias=f"seed-{args.seed}",
            example_p=example,
            tags={"profile": params.profile, "seed": args.seed, "dvc_path": str(model_file)},
        )
        write_json(info, Path("metrics/register") / f"{args.problem}-{args.variant}-{args.seed}.json")
        run.set_tags({"registered_model": info["model_uri"]})


if __name__ == "__main__":
    run_stage(main)
