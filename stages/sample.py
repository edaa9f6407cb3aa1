"""DVC stage `sample`: candidate solutions for the unseen val or test problems, from a model or a baseline.

One process per model (or per baseline arm: uniform guesses, nearest-neighbour retrieval) and split
(sample@<problem>-<variant>-<seed>-<split>, sample_<baseline>@<problem>-<split>): the raw arm, its guided arm (a
model's, from the same pass) and the projection of each (<arm>_proj, the sampling-time arms of
trajdiff.online.projection).
"""

import argparse
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa

from trajdiff.arms import ARMS, guided, refined
from trajdiff.dataset.generate import load_split
from trajdiff.dataset.splits import EVAL_SPLITS, evaluation_problems
from trajdiff.infra.io import DataError, check_archive, read_parquet, write_json, write_parquet
from trajdiff.infra.runtime import load_params, run_stage, set_up, setup_logging
from trajdiff.infra.tracking import stage_run
from trajdiff.modeling.models import load_normaliser, load_trained
from trajdiff.modeling.sampler import (
    check_retrieval,
    model_sample_pair,
    nearest_samples,
    noise_stream,
    retrieval_index,
    samples_table,
    sampling_precision,
    uniform_samples,
)
from trajdiff.online.projection import project_table
from trajdiff.problems import FEASIBLE_TOL, problem_from

logger = logging.getLogger("trajdiff.sample")


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--method", required=True, choices=[a for a, arm in ARMS.items() if arm.raw])
    ap.add_argument("--seed", type=int, default=0, help="model seed (ignored for an arm without a model)")
    ap.add_argument("--split", required=True, choices=EVAL_SPLITS, help="the split to sample (one stage each)")
    args = ap.parse_args()
    params = load_params()
    dev, trained = set_up(params), ARMS[args.method].trained
    problem = problem_from(params, args.problem)
    seed = args.seed if trained else 0
    name = f"{args.method}-{seed}" if trained else args.method
    # every input is read and checked before anything is written: a bad file stops the stage with one line
    data = Path("data") / problem.name
    problems = read_parquet(data / "problems.parquet", required=problem_columns(problem))
    ids, p = split_problems(params, problem, problems, args.split)
    model = None
    if trained:  # first: a model of other params (n_steps, say) is named as such, not as the data's mismatch
        path = Path("models") / problem.name / f"{name}.pt"
        check_archive(path)
        model = load_trained(path, problem, use_ema=params.sampling.use_ema, device=dev)
    norm = load_normaliser(data, problem)
    if ARMS[args.method].reads_training_data:  # the train split's solutions only, as the train stage reads them
        model = retrieval_index(problem, norm, *load_split(problem, data, "train"))
        try:
            check_retrieval(problem, model, params.sample_sizes[problem.name].for_split(args.split)[1])
        except ValueError as err:
            raise SystemExit(f"{data / 'solutions.parquet'}: {err}") from None
    sample_split(params, problem, args.method, seed, name, args.split, dev, model, (ids, p), norm)


def problem_columns(problem) -> list[str]:
    """The columns of problems.parquet that hold this problem's parameters (Problem.param_columns)."""
    return list(problem.param_columns(np.zeros((0, problem.param_dim))))


def split_problems(params, problem, problems, split: str) -> tuple[np.ndarray, np.ndarray]:
    """The split's unseen problems (ids, p); DataError naming problems.parquet when it cannot give them."""
    n_problems, _ = params.sample_sizes[problem.name].for_split(split)
    try:
        return evaluation_problems(
            problem, problems, split, n_problems, data_seed=params.generate[problem.name].seed, user="sample"
        )
    except (ValueError, KeyError, TypeError) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"{Path('data') / problem.name / 'problems.parquet'}: {err}") from None


def sample_split(params, problem, method, seed, name, split, dev, model, instances, norm) -> None:
    """One split: the raw (and guided) samples, then their projections, each arm with its own MLflow run.

    Each split draws from its own noise stream (sampler.noise_stream(sampling.seed, seed, split)), so its samples
    do not depend on whether the other split was sampled, before or at all.
    Args:
        model: a model arm's load_trained(...), a retrieval arm's sampler.RetrievalIndex, or None (uniform).
        instances: (ids, p) of the split's problems (split_problems); norm: the data's normaliser (a model arm
            uses the one saved in its model file).
    """
    cfg, sp, trained = params.sampling, params.sample_sizes[problem.name], ARMS[method].trained
    n_problems, n_samples = sp.for_split(split)
    precision = {}
    if trained:  # sampling.precision auto: bf16 only where native and measured faster on this model's pass
        choice = sampling_precision(cfg, problem, model[0], rows=n_problems * n_samples, device=dev)
        logger.info("sample %s %s: precision %s (%s)", name, split, choice.precision, choice.reason)
        cfg, precision = cfg.model_copy(update={"precision": choice.precision}), choice.tags()
    data, out = Path("data") / problem.name, Path("samples") / split / problem.name
    timing_dir = Path("metrics/sample") / split / problem.name
    ids, p = instances
    stream = lambda s: noise_stream(cfg.seed, s, split)  # noqa: E731
    stage_params = {
        "sampling": cfg.model_dump(),
        "sample_sizes": sp.model_dump(),
        "seeds": list(params.seeds),
        "split": split,
    }
    raw_tables = {}  # arm -> (samples table, its metrics): the bases of the projected arms
    inputs = [data / "problems.parquet"]
    inputs += [Path("models") / problem.name / f"{name}.pt"] if trained else [data / "normalisation.json"]
    inputs += [data / "solutions.parquet"] if ARMS[method].reads_training_data else []
    with stage_run(
        "sample",
        profile=params.profile,
        params=stage_params,
        problem=problem.name,
        variant=method,
        seed=seed if trained else "",
        inputs=inputs,
    ) as run:
        run.set_tags({"split": split, **precision})
        own = {}  # the arm's own metrics
        if not trained:
            table, per_sample, own = baseline_table(params, problem, method, norm, model, instances, n_samples, stream)
        else:
            net, schedule, norm, config = model  # the model's own normaliser
            x, x_guided, per_sample, extra = model_sample_pair(  # the raw and the guided arm from one pass
                problem,
                net,
                schedule,
                norm,
                p,
                n_samples=n_samples,
                prediction=config["model"]["prediction"],
                cfg=cfg,
                generator=stream(seed),
                guide=cfg.violation_guidance[problem.name].model_dump(),
                device=dev,
            )
            table = samples_table(problem, x, p, ids, n_samples=n_samples, method=method, model_seed=seed)
            guided_table, guided_metrics = guided_arm(
                problem, norm, x, x_guided, p, ids, n_samples, method, seed, per_sample, extra, split
            )
            stem = f"{guided(method).name}-{seed}"
            write_parquet(guided_table, out / f"{stem}.parquet")
            write_json(guided_metrics, timing_dir / f"{stem}.json")
            raw_tables[guided(method).name] = (guided_table, guided_metrics)
            run.log_metrics({f"guided_{k}": v for k, v in guided_metrics.items()})
        write_parquet(table, out / f"{name}.parquet")
        v = table.column("violation").to_numpy()
        metrics = {
            "sample_time_per_sample_s": per_sample,
            "n": int(len(v)),
            "violation_mean": float(v.mean()),
            "feasible_permille": float((v < FEASIBLE_TOL).mean() * 1000),
            "weights": "ema" if cfg.use_ema else "raw",
            "device": str(dev),
            "split": split,
            **own,
        }
        write_json(metrics, timing_dir / f"{name}.json")
        run.log_metrics(metrics)
        run.set_tags({"weights": metrics["weights"]})
        raw_tables = {method: (table, metrics), **raw_tables}
    p_by_id = dict(zip(ids, p))
    for base, (base_table, base_metrics) in raw_tables.items():
        project_split(params, problem, norm, base, seed, split, base_table, base_metrics, p_by_id)


def baseline_table(params, problem, method, norm, index, instances, n_samples, stream):
    """A baseline arm's samples: one block per model seed (so every arm has as many rows), uniform guesses from
    each seed's noise stream or, for a retrieval arm, its candidates (the same in every block: it draws nothing).

    Args:
        index: the retrieval arm's sampler.RetrievalIndex (None for uniform); instances: (ids, p) of the split;
        stream: model seed -> its noise generator.
    Returns:
        the samples table, the wall time per candidate (the retrieval's search; 0 for uniform guesses) and the
        arm's own metrics (the retrieval's training instances and neighbour distances).
    """
    ids, p = instances
    if ARMS[method].reads_training_data:
        x, _, dist, per_sample = nearest_samples(problem, norm, index, p, n_samples)
        blocks = {s: x for s in params.seeds}
        own = {
            "n_train_instances": int(len(index.ids)),
            "neighbour_distance_mean": float(dist.mean()) if len(dist) else None,
            "neighbour_distance_max": float(dist.max()) if len(dist) else None,
        }
    else:
        blocks = {s: uniform_samples(problem, norm, len(ids), n_samples, stream(s)) for s in params.seeds}
        per_sample, own = 0.0, {}
    tables = [
        samples_table(problem, x, p, ids, n_samples=n_samples, method=method, model_seed=s) for s, x in blocks.items()
    ]
    return pa.concat_tables(tables), per_sample, own


def guided_arm(problem, norm, x, x_guided, p, ids, n_samples, method, seed, per_sample, extra, split):
    """The guided arm <method>_guided-<seed>: its samples table, and its metrics (cost per sample, and its moves
    against the raw samples)."""
    table = samples_table(problem, x_guided, p, ids, n_samples=n_samples, method=guided(method).name, model_seed=seed)
    v, dz = table.column("violation").to_numpy(), norm.x_to_unit(x_guided) - norm.x_to_unit(x)
    return (
        table,
        {
            "sample_time_per_sample_s": per_sample + extra,  # what a user pays per candidate for guided sampling
            "extra_time_per_sample_s": extra,
            "extra_cost_ratio": extra / per_sample if per_sample > 0 else None,
            "n": int(len(v)),
            "violation_mean": float(v.mean()),
            "feasible_permille": float((v < FEASIBLE_TOL).mean() * 1000),
            "tf_rel_change_mean": float(np.mean(np.abs(x_guided[:, 0] - x[:, 0]) / x[:, 0])),
            "control_rms_change": float(np.sqrt(np.mean(dz[:, 1:] ** 2))),
            "split": split,
        },
    )


def project_split(params, problem, norm, base, seed, split, base_table, base_metrics, p_by_id) -> None:
    """The sampling-time arm <base>_proj of one split: the terminal projection of each sample of `base`."""
    cfg = params.projection.for_problem(problem.name)  # projection.per_problem.<problem> applied
    arm, seeded = refined(base), ARMS[base].seeded
    stem = f"{arm.name}-{seed}" if seeded else arm.name
    with stage_run(
        "project",
        profile=params.profile,
        params={"projection": cfg.model_dump(), "split": split},
        problem=problem.name,
        variant=arm.name,
        seed=seed if seeded else "",
        inputs=[
            Path("data") / problem.name / "problems.parquet",
            Path("data") / problem.name / "normalisation.json",
            Path("samples") / split / problem.name / (f"{base}-{seed}.parquet" if seeded else f"{base}.parquet"),
        ],
    ) as run:
        run.set_tags({"split": split, "base_arm": base})
        table, metrics = project_table(
            problem,
            norm,
            base_table,
            p_by_id,
            base_metrics,
            arm=arm.name,
            **cfg.options(),
        )
        metrics["split"] = split
        write_parquet(table, Path("samples") / split / problem.name / f"{stem}.parquet")
        write_json(metrics, Path("metrics/sample") / split / problem.name / f"{stem}.json")
        run.log_metrics(metrics)


if __name__ == "__main__":
    run_stage(main)
