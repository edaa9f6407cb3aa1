"""DVC stage `register`: a problem's trained models into the MLflow Model Registry as pyfuncs.

Each registered as trajdiff-<problem>-<variant>, alias seed-<seed>, with its own MLflow run.
"""

import argparse
from pathlib import Path

from trajdiff.dataset.generate import SPLIT_OFFSETS
from trajdiff.infra.io import check_archive, write_json
from trajdiff.infra.runtime import load_params, run_stage, setup_logging
from trajdiff.infra.tracking import register_model, stage_run
from trajdiff.modeling.models import load_trained
from trajdiff.problems import problem_from


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    problem = problem_from(params, args.problem)
    _, example = problem.sample_instances(2, params.generate[args.problem].seed + SPLIT_OFFSETS["val"])
    for variant in params.variants:  # every model file read and checked before anything is registered or written
        for seed in params.seeds:
            check_archive(model_file := Path("models") / args.problem / f"{variant}-{seed}.pt")
            load_trained(model_file, problem, use_ema=True)
    registered = {}
    for variant in params.variants:
        for seed in params.seeds:
            model_file = Path("models") / args.problem / f"{variant}-{seed}.pt"
            with stage_run(
                "register",
                profile=params.profile,
                params={"model_file": str(model_file)},
                problem=args.problem,
                variant=variant,
                seed=seed,
                inputs=[model_file],
                live=True,  # the model is logged into the run: it opens in the store now
            ) as run:
                info = register_model(
                    run,
                    model_file,
                    name=f"trajdiff-{args.problem}-{variant}",
                    alias=f"seed-{seed}",
                    example_p=example,
                    tags={"profile": params.profile, "seed": seed, "dvc_path": str(model_file)},
                )
                run.set_tags({"registered_model": info["model_uri"]})
            registered[f"{variant}-{seed}"] = info
    write_json(registered, Path("metrics/register") / f"{args.problem}.json")


if __name__ == "__main__":
    run_stage(main)
