"""DVC stage `project`: the sampling-time arm <arm>_proj, each sample of <arm> (raw or guided) projected onto V = 0."""

import argparse
from pathlib import Path

import numpy as np
import pyarrow as pa

from trajdiff.arms import ARMS, refined
from trajdiff.io import read_json, read_parquet, write_json, write_parquet
from trajdiff.models import load_normaliser
from trajdiff.problems import FEASIBLE_TOL
from trajdiff.projection import project
from trajdiff.runtime import load_params, problem_from, run_stage, set_up, setup_logging
from trajdiff.sampler import samples_table
from trajdiff.splits import EVAL_SPLITS, evaluation_problems
from trajdiff.tracking import stage_run


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--arm", required=True, choices=[a for a, arm in ARMS.items() if arm.source != "refine"])
    ap.add_argument("--seed", type=int, default=0, help="model seed (ignored for an arm without a model)")
    ap.add_argument("--split", required=True, choices=EVAL_SPLITS)
    args = ap.parse_args()
    params = load_params()
    set_up(params)
    problem, sp = problem_from(params, args.problem), params.sample_sizes[args.problem]
    cfg = params.projection.for_problem(args.problem)  # projection.per_problem.<problem> applied
    base, out_arm = ARMS[args.arm], refined(args.arm)
    stem = f"{args.arm}-{args.seed}" if base.seeded else args.arm
    out_stem = f"{out_arm.name}-{args.seed}" if base.seeded else out_arm.name
    data, samples_dir = Path("data") / args.problem, Path("samples") / args.split / args.problem
    timing_dir = Path("metrics/sample") / args.split / args.problem
    n_problems, _ = sp.for_split(args.split)
    ids, p_all = evaluation_problems(
        problem,
        read_parquet(data / "problems.parquet"),
        args.split,
        n_problems,
        data_seed=params.generate[args.problem].seed,
        user="project",
    )
    p_by_id = dict(zip(ids, p_all))
    raw = read_parquet(samples_dir / f"{stem}.parquet")
    raw_timing = read_json(timing_dir / f"{stem}.json")
    raw_time = raw_timing["sample_time_per_sample_s"]
    norm = load_normaliser(data, problem)
    with stage_run(
        "project",
        profile=params.profile,
        params={"projection": cfg.model_dump(), "split": args.split},
        problem=args.problem,
        variant=out_arm.name,
        seed=args.seed if base.seeded else "",
        inputs=[data / "problems.parquet", data / "normalisation.json", samples_dir / f"{stem}.parquet"],
    ) as run:
        run.set_tags({"split": args.split, "base_arm": args.arm})
        x0, p = np.stack(raw.x.to_numpy()), np.stack([p_by_id[i] for i in raw.problem_id])
        res = project(problem, norm, x0, p, steps=cfg.steps, lr=cfg.lr, batch_size=cfg.batch_size)
        blocks = []
        for seed, idx in raw.groupby("model_seed", sort=False).indices.items():  # uniform: one block per seed
            rows = raw.iloc[idx]
            n_samples = int(rows.sample_idx.max()) + 1
            blocks.append(
                samples_table(
                    problem,
                    res.x[idx],
                    p[idx][::n_samples],
                    rows.problem_id.to_numpy()[::n_samples],
                    n_samples=n_samples,
                    method=out_arm.name,
                    model_seed=int(seed),
                )
            )
        table = pa.concat_tables(blocks)
        table = table.append_column("raw_violation", pa.array(raw.violation.to_numpy()))
        table = table.append_column("projection_steps", pa.array(res.steps_taken))
        write_parquet(table, samples_dir / f"{out_stem}.parquet")
        dz = norm.x_to_unit(res.x) - norm.x_to_unit(x0)
        per_sample = res.wall_s / max(len(x0), 1)
        # A base arm that is itself sampling-time (a guided arm) brings its own extra time on top of the unguided
        # sampling: the extra cost of this arm is both methods', against the unguided sampling time per sample.
        base_extra = raw_timing.get("extra_time_per_sample_s") or 0.0
        extra, plain_time = base_extra + per_sample, raw_time - base_extra
        metrics = {
            "sample_time_per_sample_s": raw_time + per_sample,  # what a user pays per candidate: sampling + S
            "projection_time_per_sample_s": per_sample,
            "projection_cost_ratio": per_sample / raw_time if raw_time > 0 else None,
            "extra_time_per_sample_s": extra,  # the names every sampling-time arm shares (the report's)
            "extra_cost_ratio": extra / plain_time if plain_time > 0 else None,
            "n": int(len(x0)),
            "feasible_permille_raw": float((raw.violation.to_numpy() < FEASIBLE_TOL).mean() * 1000),
            "feasible_permille": float((res.violation < FEASIBLE_TOL).mean() * 1000),
            "violation_mean": float(res.violation.mean()),
            "tf_rel_change_mean": float(np.mean(np.abs(res.x[:, 0] - x0[:, 0]) / x0[:, 0])),
            "control_rms_change": float(np.sqrt(np.mean(dz[:, 1:] ** 2))),
            "steps_taken_mean": float(res.steps_taken.mean()),
            "split": args.split,
        }
        write_json(metrics, timing_dir / f"{out_stem}.json")
        run.log_metrics(metrics)


if __name__ == "__main__":
    run_stage(main)
