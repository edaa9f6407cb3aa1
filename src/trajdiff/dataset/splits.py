"""The roles of the three splits: train fits, val decides, test confirms (spec §6), and their problem sets."""

from __future__ import annotations

import numpy as np
import pandas as pd

from trajdiff.dataset.generate import SPLIT_OFFSETS, params_from_table
from trajdiff.problems import Problem

ROLES = {
    "train": "fits the models",
    "val": "decides: every probe, sweep and recipe choice",
    "test": "confirms: read only by the reporting stages",
}
REPORTING_STAGES = ("sample", "project", "evaluate", "warmstart", "time_to_solution", "report")
EVAL_SPLITS = ("val", "test")


class SplitRoleError(ValueError):
    """A tool that decides (a probe, a sweep helper) asked for the test split."""


def check_split_use(split: str, *, user: str) -> None:
    """Refuse test problems to anything but the reporting stages.

    Args:
        split: 'val' or 'test'; user: the stage or tool asking (e.g. 'sample', 'effect_probe').
    Raises:
        SplitRoleError: test asked for by a user outside REPORTING_STAGES; ValueError: an unknown split.
    """
    if split not in EVAL_SPLITS:
        raise ValueError(f"split must be one of {list(EVAL_SPLITS)}, got {split!r}")
    if split == "test" and user not in REPORTING_STAGES:
        raise SplitRoleError(
            f"{user} may not read the test problems: test {ROLES['test']} "
            f"({', '.join(REPORTING_STAGES)}); probes, sweeps and recipe choices use --split val"
        )


def evaluation_problems(
    problem: Problem, problems_df: pd.DataFrame, split: str, n: int, *, data_seed: int, user: str
) -> tuple[np.ndarray, np.ndarray]:
    """The unseen problems whose raw samples a stage or probe scores: (ids [n], p [n, P]).

    test: the first n test instances of the data (they have best-known optima for Table 2).
    val: the first n instances of the val seed range, drawn here: raw-sample statistics need instances only,
    so val can have more problems than the generate stage solved (its first n_val are those, the prefix).

    Args:
        problems_df: data/<problem>/problems.parquet; data_seed: generate.<problem>.seed; user: see check_split_use.
    """
    check_split_use(split, user=user)
    if split == "val":
        return problem.sample_instances(n, data_seed + SPLIT_OFFSETS["val"])
    test = problems_df[problems_df.split == "test"].sort_values("problem_id").head(n)
    if len(test) < n:
        raise ValueError(f"asked for {n} test problems, the data has {len(test)}")
    return test.problem_id.to_numpy(), params_from_table(problem, test)
