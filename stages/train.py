"""DVC stage `train`: one denoiser per (trained arm, seed) of a problem, runtime.train_workers of them at once."""

import argparse
import logging
from pathlib import Path

from trajdiff.infra.runtime import device, load_params, run_stage, setup_logging
from trajdiff.infra.tracking import stage_run
from trajdiff.modeling.models import load_mu_curve
from trajdiff.modeling.training import TrainJob, load_training_data, train_models, train_precision, train_workers
from trajdiff.problems import problem_from

logger = logging.getLogger("trajdiff.train")


def check_inputs(params, problem: str) -> None:
    """Read every input the models need once (data/<problem>, and gt/<problem>/curve.parquet when an arm has a
    constraint term): a missing or damaged file stops the stage with one line (io.DataError) before any worker."""
    load_training_data(params, problem)
    if any(params.loss_term(v) is not None for v in params.variants):  # every constraint term's loss reads it
        load_mu_curve(Path("gt") / problem)


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    problem_from(params, args.problem), device(params)  # a bad problem or device stops here, before any worker
    check_inputs(params, args.problem)  # so does a bad data or curve file: before any model is trained or written
    rt = params.runtime
    threads = rt.model_threads  # each model's torch threads: they set its numerics
    choice = train_precision(params, args.problem, threads)  # auto: bf16 only where native and measured faster
    logger.info("train %s: precision %s (%s)", args.problem, choice.precision, choice.reason)
    jobs = [TrainJob(args.problem, v, s, threads, choice.precision) for v in params.variants for s in params.seeds]

    def log(job: TrainJob, result: dict) -> None:
        """One MLflow run per model, once it is written (the workers do not touch the tracking store)."""
        paths = job.paths()
        with stage_run(
            "train",
            profile=params.profile,
            params={
                **result["stage_params"],
                **{k: result["metrics"][k] for k in ("n_train", "n_val")},
                "threads": job.threads,
            },
            problem=job.problem,
            variant=job.variant,
            seed=job.seed,
            inputs=result["inputs"],
        ) as run:
            run.set_tags(choice.tags())
            run.log_metrics(result["metrics"])
            run.log_series(result["history"])
            run.log_artifact(paths["plot"])
            if result["constrained"]:  # the violation term per diffusion-step bucket: diag_<column> series
                run.log_series(
                    [{("diag_" + k if k != "step" else k): v for k, v in r.items()} for r in result["diag_history"]]
                )
                run.log_artifact(paths["diag_plot"])
            run.log_artifact(paths["model"], "model")

    train_models(params, jobs, workers=train_workers(rt.train_workers, threads, jobs=len(jobs)), on_done=log)


if __name__ == "__main__":
    run_stage(main)
