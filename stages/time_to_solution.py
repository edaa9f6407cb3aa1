"""DVC stage `time_to_solution`: Table 3, test instances one at a time, each arm's candidates solved in a pool."""

import argparse
from pathlib import Path

import pyarrow as pa
import torch

from trajdiff.arms import get_arm, present, root
from trajdiff.dataset.generate import load_split
from trajdiff.dataset.splits import evaluation_problems
from trajdiff.evaluation.time_to_solution import plot_curves, prepare_arms, run_table, summarise, with_gaps
from trajdiff.evaluation.warmstart import arm_solvers, best_known
from trajdiff.infra.io import problem_columns, read_parquet, write_json, write_parquet
from trajdiff.infra.machine import machine_tags
from trajdiff.infra.runtime import load_params, run_stage, setup_logging
from trajdiff.infra.tracking import stage_run
from trajdiff.modeling.models import load_normaliser
from trajdiff.modeling.sampler import retrieval_index
from trajdiff.problems import problem_from
from trajdiff.solving.pool import SolverPool

SPLIT = "test"  # Table 3 is a reported result: test problems only


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    problem, tp = problem_from(params, args.problem), params.time_to_solution[args.problem]
    torch.set_num_threads(params.runtime.threads)  # the sampling's; the solver processes keep one OpenMP thread
    data = Path("data") / args.problem
    arms = [a for a in present(params.variants) if tp.arms is None or a in tp.arms]
    # every input read and checked before the solver processes start and before any output
    problems = read_parquet(data / "problems.parquet", required=problem_columns(problem))
    reference = best_known(read_parquet(data / "attempts.parquet"))
    ids, p = evaluation_problems(
        problem, problems, SPLIT, tp.n_problems, data_seed=params.generate[args.problem].seed, user="time_to_solution"
    )
    norm = load_normaliser(data, problem)
    retrieval = any(get_arm(root(a)).reads_training_data for a in arms)
    index = retrieval_index(problem, norm, *load_split(problem, data, "train")) if retrieval else None
    solvers = arm_solvers(
        problem,
        params.solver,
        params.warmstart[args.problem].solvers,
        arms,
        max_iter=params.generate[args.problem].max_iter,
    )
    ready = prepare_arms(
        problem, params, arms, solvers, norm=norm, index=index, model_dir=Path("models") / args.problem, k=tp.k
    )
    stage_params = {
        "time_to_solution": tp.model_dump(),
        "solvers": {a: name for a, (name, _) in solvers.items()},
        "workers": params.solver.workers,
    }
    inputs = [data / "problems.parquet", data / "attempts.parquet", data / "solutions.parquet"]
    with stage_run(
        "time_to_solution", profile=params.profile, params=stage_params, problem=args.problem, inputs=inputs
    ) as run:
        with SolverPool([spec for _, spec in solvers.values()], workers=params.solver.workers) as pool:
            events = run_table(
                problem, pool, ready, ids, p, k=tp.k, order_seed=tp.order_seed, sampling_seed=params.sampling.seed
            )
        events = with_gaps(events, reference)
        tables = Path("tables") / SPLIT / args.problem
        write_parquet(pa.Table.from_pandas(events, preserve_index=False), tables / "time_to_solution.parquet")
        head, curves = summarise(events, n_boot=params.evaluate.bootstrap, seed=params.evaluate.seed)
        head.update(k=tp.k, n_problems=int(len(ids)), workers=params.solver.workers, machine=machine_tags())
        for path in (
            Path("metrics/headline") / f"time_to_solution_{args.problem}.json",
            tables / "time_to_solution.json",
        ):
            write_json({args.problem: head}, path)
        plot_curves(curves, Path("plots/time_to_solution") / f"{args.problem}.png", title=f"{args.problem}: k = {tp.k}")
        run.log_metrics(
            {
                f"{a}.{m}": v
                for a, stats in head.items()
                if isinstance(stats, dict) and a in ready
                for m, v in stats.items()
            }
        )


if __name__ == "__main__":
    run_stage(main)
