"""Split roles: val decides, test is read only by the reporting stages; val instances extend the solved ones."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from trajdiff.dataset.generate import instances_table, split_instances
from trajdiff.dataset.splits import SplitRoleError, check_split_use, evaluation_problems
from trajdiff.evaluation.warmstart import pick_starts
from trajdiff.problems import get_problem

ROOT = Path(__file__).resolve().parents[1]


def test_test_split_is_refused_outside_the_reporting_stages():
    for stage in ("sample", "evaluate", "warmstart", "report"):
        check_split_use("test", user=stage)
    check_split_use("val", user="effect_probe")
    with pytest.raises(SplitRoleError, match="effect_probe may not read the test problems.*--split val"):
        check_split_use("test", user="effect_probe")
    with pytest.raises(ValueError, match="split must be one of"):
        check_split_use("train", user="sample")


def test_probe_tool_refuses_test_with_a_message():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks/effect_probe.py"), "--split", "test"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode != 0
    assert "effect_probe may not read the test problems" in out.stderr and "Traceback" not in out.stderr


def test_val_problems_extend_the_solved_val_instances_and_avoid_test():
    problem = get_problem("tabletop")
    inst = split_instances(problem, seed=5, n_train=3, n_val=2, n_test=4)
    table = pd.DataFrame(instances_table(problem, inst).to_pylist())
    ids, p = evaluation_problems(problem, table, "val", 6, data_seed=5, user="sample")
    solved = inst[inst.split == "val"]
    assert len(ids) == 6 and ids[:2].tolist() == solved.problem_id.tolist()  # the solved ones are the prefix
    np.testing.assert_array_equal(p[:2], np.stack(solved.p.to_numpy()))
    assert not set(ids) & set(inst.problem_id[inst.split != "val"])
    t_ids, t_p = evaluation_problems(problem, table, "test", 3, data_seed=5, user="sample")
    assert t_ids.tolist() == sorted(inst.problem_id[inst.split == "test"])[:3]
    with pytest.raises(ValueError, match="asked for 9 test problems, the data has 4"):
        evaluation_problems(problem, table, "test", 9, data_seed=5, user="sample")


def test_warm_start_order_interleaves_every_method_over_the_whole_order():
    rows = [
        {"problem_id": pid, "method": m, "model_seed": s, "sample_idx": k}
        for m in ("constrained", "vanilla", "uniform")
        for s in range(3)
        for pid in range(100, 200)
        for k in range(10)
    ]
    samples = pd.DataFrame(rows)
    starts = pick_starts(samples, n_problems=100, n_samples=10, order_seed=0)
    assert starts.solve_order.tolist() == list(range(len(starts)))  # submitted in solve order
    assert len(starts) == 9000 and not starts.duplicated(["problem_id", "method", "model_seed", "sample_idx"]).any()
    tenth = starts.solve_order * 10 // len(starts)
    share = pd.crosstab(tenth, starts.method) / (len(starts) / 10)
    assert (share.to_numpy() > 0.28).all() and (share.to_numpy() < 0.39).all()  # each method ~1/3 of every tenth
    again = pick_starts(samples.sample(frac=1, random_state=1), n_problems=100, n_samples=10, order_seed=0)
    pd.testing.assert_frame_equal(starts, again)  # a function of the rows, not their order
    assert not starts.equals(pick_starts(samples, n_problems=100, n_samples=10, order_seed=1))


def test_noise_streams_are_apart_per_split_and_seed_and_follow_the_documented_seed():
    from trajdiff.modeling.sampler import noise_stream

    draw = lambda g: torch.rand(4, generator=g)  # noqa: E731
    # the sample stage's seed: sampling.seed * 1_000_003 + model seed + 7_919 * (0 for test, 1 for val)
    assert torch.equal(draw(noise_stream(3, 2, "val")), draw(torch.Generator().manual_seed(3 * 1_000_003 + 2 + 7_919)))
    assert torch.equal(draw(noise_stream(3, 2, "test")), draw(torch.Generator().manual_seed(3 * 1_000_003 + 2)))
    firsts = {float(draw(noise_stream(0, s, split))[0]) for s in range(3) for split in ("val", "test")}
    assert len(firsts) == 6
    with pytest.raises(ValueError, match="split must be one of"):
        noise_stream(0, 0, "train")
