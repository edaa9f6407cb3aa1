"""What the model probes share: their common options, the workspace's models and val problems, one JSON line a row."""

import json
from pathlib import Path


def emit(row: dict, out: str | None) -> None:
    """Print `row` as one JSON line and, with `out`, append the same line to that file."""
    line = json.dumps(row)
    print(line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")


def val_problems(params, problem, n: int, *, user: str):
    """The first n val problems of the workspace (splits.evaluation_problems; the probes read val only).

    Returns:
        (ids [n], p [n, P]).
    """
    import pandas as pd

    from trajdiff.dataset.splits import evaluation_problems

    problems = pd.read_parquet(Path("data") / problem.name / "problems.parquet")
    return evaluation_problems(problem, problems, "val", n, data_seed=params.generate[problem.name].seed, user=user)


def add_model_probe_args(ap, *, problem: str, threads: int) -> None:
    """--problem, --models (<arm>-<seed> files under models/P), --threads and --out, with these defaults."""
    ap.add_argument("--problem", default=problem)
    ap.add_argument("--models", nargs="+", default=["constrained-0"], help="model files <arm>-<seed> under models/P")
    ap.add_argument("--threads", type=int, default=threads)
    ap.add_argument("--out", help="append the JSON lines to this file")


def probe_workspace(args):
    """(params, problem) of the DVC workspace's params.yaml, with torch on args.threads threads."""
    from trajdiff.infra.runtime import load_params, set_threads
    from trajdiff.problems import problem_from

    params = load_params()
    set_threads(args.threads)
    return params, problem_from(params, args.problem)


def workspace_model(problem, name: str, *, use_ema: bool):
    """models.load_trained of models/<problem>/<name>.pt: (model, schedule, normaliser, config)."""
    from trajdiff.modeling.models import load_trained

    return load_trained(Path("models") / problem.name / f"{name}.pt", problem, use_ema=use_ema)
