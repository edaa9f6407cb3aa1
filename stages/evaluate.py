"""DVC stage `evaluate`: Table 1 (raw-sample violation) of one split with two-level bootstrap CIs, and its figures."""

import argparse
from pathlib import Path

from trajdiff.arms import present
from trajdiff.dataset.splits import EVAL_SPLITS, check_split_use
from trajdiff.evaluation.bootstrap import paired_bootstrap, seed_pair_wins
from trajdiff.evaluation.figures import violation_cdf_figure, violation_hist_figure
from trajdiff.evaluation.paper_tables import (
    headline,
    load_samples,
    log_violation_quantiles,
    objective_stats,
    refined_comparisons,
    table1,
    table1_frame,
    trained_comparisons,
    with_rel_objective,
)
from trajdiff.evaluation.warmstart import best_known
from trajdiff.infra.io import read_parquet, write_bytes_atomic, write_json
from trajdiff.infra.runtime import load_params, run_stage, setup_logging
from trajdiff.infra.tracking import stage_run

STATS = ("q25", "feasible_permille")


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--split", required=True, choices=EVAL_SPLITS)
    args = ap.parse_args()
    check_split_use(args.split, user="evaluate")
    params = load_params()
    if args.problem not in params.problems:
        raise SystemExit(f"problem {args.problem!r} is not in params.problems {list(params.problems)}")
    cfg, out = params.evaluate, Path("tables") / args.split / args.problem
    samples = load_samples(
        Path("samples") / args.split / args.problem, params.seeds, methods=present(params.variants), with_x=True
    )
    best = best_known(read_parquet(Path("data") / args.problem / "attempts.parquet"))
    samples = with_rel_objective(samples, best).drop(columns="x")
    stage_params = {"evaluate": cfg.model_dump(), "seeds": list(params.seeds), "split": args.split}
    inputs = [Path("samples") / args.split / args.problem, Path("data") / args.problem / "attempts.parquet"]
    with stage_run("evaluate", profile=params.profile, params=stage_params, problem=args.problem, inputs=inputs) as run:
        run.set_tags({"split": args.split})
        t1 = table1(samples)
        boot = {s: paired_bootstrap(samples, stat=s, n_boot=cfg.bootstrap, seed=cfg.seed) for s in STATS}
        given = {
            s: paired_bootstrap(samples, stat=s, n_boot=cfg.bootstrap, seed=cfg.seed, resample_seeds=False)
            for s in STATS
        }
        pairs = {s: seed_pair_wins(samples, stat=s) for s in STATS}
        refined = refined_comparisons(samples, n_boot=cfg.bootstrap, seed=cfg.seed)
        trained = trained_comparisons(samples, n_boot=cfg.bootstrap, seed=cfg.seed)
        objective = objective_stats(samples)
        write_json(
            {
                "table1": t1,
                "bootstrap": boot,
                "bootstrap_given_models": given,
                "seed_pairs": pairs,
                "refined": refined,
                "trained": trained,
                "objective": objective,
                "split": args.split,
                "profile": params.profile,
            },
            out / "table1.json",
        )
        write_json(headline(t1, boot), Path("metrics/headline") / args.split / f"{args.problem}.json")
        write_bytes_atomic(table1_frame(t1).to_csv(index=False).encode(), out / "table1.csv")
        quantiles = log_violation_quantiles(samples).to_csv(index=False, float_format="%.6g")
        write_bytes_atomic(quantiles.encode(), out / "violation_log10_quantiles.csv")
        title = f"{args.problem} ({args.split}): violation of raw samples"
        violation_cdf_figure(samples, out / "violation_cdf.png", title=title)
        violation_hist_figure(samples, out / "violation_hist.png", title=title)
        run.log_metrics(
            {
                "table1": {m: {**d["pooled"], "seed_spread": d["seed_spread"] or {}} for m, d in t1.items()},
                "bootstrap": boot,
                "bootstrap_given_models": given,
                "seed_pair_wins": {s: pairs[s]["wins"] for s in STATS},
                "refined": refined,
                "trained": {k: {s: v[s] for s in STATS} for k, v in trained.items()},
                "objective": objective,
            }
        )
        for f in (
            "table1.json",
            "table1.csv",
            "violation_cdf.png",
            "violation_hist.png",
            "violation_log10_quantiles.csv",
        ):
            run.log_artifact(out / f)


if __name__ == "__main__":
    run_stage(main)
