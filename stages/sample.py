"""DVC stage `sample`: candidate solutions for unseen val or test problems, from a model or uniform."""

import argparse
from pathlib import Path

import numpy as np
import pyarrow as pa

from trajdiff.arms import ARMS, guided
from trajdiff.io import read_parquet, write_json, write_parquet
from trajdiff.models import load_normaliser, load_trained
from trajdiff.problems import FEASIBLE_TOL
from trajdiff.runtime import load_params, problem_from, run_stage, set_up, setup_logging
from trajdiff.sampler import model_sample_pair, noise_stream, samples_table, uniform_samples
from trajdiff.splits import EVAL_SPLITS, evaluation_problems
from trajdiff.tracking import stage_run


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--method", required=True, choices=list(ARMS), help="the arm (trajdiff.arms)")
    ap.add_argument("--seed", type=int, default=0, help="model seed (ignored for an arm without a model)")
    ap.add_argument("--split", required=True, choices=EVAL_SPLITS)
    args = ap.parse_args()
    params = load_params()
    dev, trained = set_up(params), ARMS[args.method].trained
    problem, cfg, sp = problem_from(params, args.problem), params.sampling, params.sample_sizes[args.problem]
    n_problems, n_samples = sp.for_split(args.split)
    data = Path("data") / args.problem
    ids, p = evaluation_problems(
        problem,
        read_parquet(data / "problems.parquet"),
        args.split,
        n_problems,
        data_seed=params.generate[args.problem].seed,
        user="sample",
    )
    seed = args.seed if trained else 0
    name = f"{args.method}-{seed}" if trained else args.method
    stream = lambda s: noise_stream(cfg.seed, s, args.split)  # noqa: E731
    stage_params = {
        "sampling": cfg.model_dump(),
        "sample_sizes": sp.model_dump(),
        "seeds": list(params.seeds),
        "split": args.split,
    }
    with stage_run(
        "sample",
        profile=params.profile,
        params=stage_params,
        problem=args.problem,
        variant=args.method,
        seed=seed if trained else "",
        inputs=[data / "problems.parquet"]
        + ([Path("models") / args.problem / f"{name}.pt"] if trained else [data / "normalisation.json"]),
    ) as run:
        run.set_tags({"split": args.split})
        if not trained:  # uniform: one block of guesses per model seed, so every arm has as many rows
            norm = load_normaliser(data, problem)
            tables = [
                samples_table(
                    problem,
                    uniform_samples(problem, norm, n_problems, n_samples, stream(s)),
                    p,
                    ids,
                    n_samples=n_samples,
                    method=args.method,
                    model_seed=s,
                )
                for s in params.seeds
            ]
            table, per_sample = pa.concat_tables(tables), 0.0
        else:
            model, schedule, norm, config = load_trained(
                Path("models") / args.problem / f"{name}.pt", problem, use_ema=cfg.use_ema, device=dev
            )
            x, x_guided, per_sample, extra = model_sample_pair(  # the raw and the guided arm from one pass
                problem,
                model,
                schedule,
                norm,
                p,
                n_samples=n_samples,
                prediction=config["model"]["prediction"],
                cfg=cfg,
                generator=stream(seed),
                guide=cfg.violation_guidance[args.problem].model_dump(),
                device=dev,
            )
            table = samples_table(problem, x, p, ids, n_samples=n_samples, method=args.method, model_seed=seed)
            guided_metrics = write_guided(problem, norm, x, x_guided, p, ids, n_samples, args, seed, per_sample, extra)
        write_parquet(table, Path("samples") / args.split / args.problem / f"{name}.parquet")
        v = table.column("violation").to_numpy()
        metrics = {
            "sample_time_per_sample_s": per_sample,
            "n": int(len(v)),
            "violation_mean": float(v.mean()),
            "feasible_permille": float((v < 1e-3).mean() * 1000),
            "weights": "ema" if cfg.use_ema else "raw",
            "device": str(dev),
            "split": args.split,
        }
        write_json(metrics, Path("metrics/sample") / args.split / args.problem / f"{name}.json")
        run.log_metrics(metrics)
        if trained:
            run.log_metrics({f"guided_{k}": v for k, v in guided_metrics.items()})
        run.set_tags({"weights": metrics["weights"]})


def write_guided(problem, norm, x, x_guided, p, ids, n_samples, args, seed, per_sample, extra) -> dict:
    """The guided arm <method>_guided-<seed>: its samples, and its cost and moves against the raw samples
    (returned too)."""
    method = guided(args.method).name
    name = f"{method}-{seed}"
    table = samples_table(problem, x_guided, p, ids, n_samples=n_samples, method=method, model_seed=seed)
    write_parquet(table, Path("samples") / args.split / args.problem / f"{name}.parquet")
    v, dz = table.column("violation").to_numpy(), norm.x_to_unit(x_guided) - norm.x_to_unit(x)
    metrics = {
        "sample_time_per_sample_s": per_sample + extra,  # what a user pays per candidate for guided sampling
        "extra_time_per_sample_s": extra,
        "extra_cost_ratio": extra / per_sample if per_sample > 0 else None,
        "n": int(len(v)),
        "violation_mean": float(v.mean()),
        "feasible_permille": float((v < FEASIBLE_TOL).mean() * 1000),
        "tf_rel_change_mean": float(np.mean(np.abs(x_guided[:, 0] - x[:, 0]) / x[:, 0])),
        "control_rms_change": float(np.sqrt(np.mean(dz[:, 1:] ** 2))),
        "split": args.split,
    }
    write_json(metrics, Path("metrics/sample") / args.split / args.problem / f"{name}.json")
    return metrics


if __name__ == "__main__":
    run_stage(main)
