"""The probes' output: one JSON line per row on stdout, appended to --out too when given."""

import json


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
    from pathlib import Path

    import pandas as pd

    from trajdiff.splits import evaluation_problems

    problems = pd.read_parquet(Path("data") / problem.name / "problems.parquet")
    return evaluation_problems(problem, problems, "val", n, data_seed=params.generate[problem.name].seed, user=user)
