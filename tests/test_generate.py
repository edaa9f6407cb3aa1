"""The generate stage: stored optima are feasible, bytes do not depend on workers, failures leave nothing
half-written."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from trajdiff.dataset.generate import generate, load_split, normalisation_from
from trajdiff.infra.config import render_profile
from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_stored_solutions_are_feasible_by_both_implementations(small_data, name):
    problem = get_problem(name)
    sols = pd.read_parquet(small_data[name] / "solutions.parquet")
    assert len(sols) > 0
    assert list(sols.columns) == ["problem_id", "start_idx", "x", "objective", "iterations", "status"]
    for split in ("train", "val", "test"):
        x, p, ids = load_split(problem, small_data[name], split)
        if not len(x):
            continue
        V = problem.violation(torch.as_tensor(x), torch.as_tensor(p)).numpy()
        f = problem.casadi_violation()
        Vc = np.array([float(f(xi, pi)[0]) for xi, pi in zip(x, p)])
        assert (V < 1e-3).all() and (Vc < 1e-3).all()
        assert (x[:, 0] <= problem.tf_filter).all()
        assert (np.abs(x[:, 1:]) <= 1 + 1e-9).all()
    probs = pd.read_parquet(small_data[name] / "problems.parquet")
    assert set(probs.split) == {"train", "val", "test"}
    assert len(set(probs.seed)) == len(probs)  # disjoint seed ranges
    attempts = pd.read_parquet(small_data[name] / "attempts.parquet")
    assert len(attempts) == 6 * 3 + 2 * 3 + 2 * 2 and attempts.kept.sum() == len(sols)


def test_duplicates_are_dropped_within_an_instance(small_data):
    sols = pd.read_parquet(small_data["tabletop"] / "solutions.parquet")
    for _, grp in sols.groupby("problem_id"):
        x = np.stack(grp.x.to_numpy())
        for i in range(len(x)):
            for j in range(i):
                assert np.abs(x[i] - x[j]).max() >= 1e-3


def test_normalisation_uses_the_data_minimum(small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    x, _, _ = load_split(problem, small_data["tabletop"], "train")
    assert norm.x_lo[0] <= x[:, 0].min() < norm.x_lo[0] + 0.01
    assert norm.x_hi[0] == problem.tf_filter


def _digest(d: Path) -> dict[str, str]:
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(d.glob("*.parquet"))}


def test_one_and_two_workers_give_identical_bytes(tmp_path):
    problem = get_problem("twocar")
    kw = dict(n_train=4, n_val=1, n_test=1, starts=3, test_starts=2, seed=5, dedupe_tol=1e-3, progress=False)
    generate(problem, SolverSpec("twocar"), tmp_path / "w1", workers=1, **kw)
    generate(problem, SolverSpec("twocar"), tmp_path / "w2", workers=2, **kw)
    d1, d2 = _digest(tmp_path / "w1"), _digest(tmp_path / "w2")
    assert set(d1) == {"problems.parquet", "solutions.parquet", "attempts.parquet"}
    assert d1 == d2


def _project(tmp_path: Path, **generate_overrides) -> Path:
    raw = render_profile("smoke")
    raw["generate"]["tabletop"].update(generate_overrides)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw))
    return tmp_path


def test_interrupted_generate_leaves_no_partial_output(tmp_path):
    proj = _project(tmp_path, n_train=400)
    log = tmp_path.parent / f"{tmp_path.name}-stderr.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "stages/generate.py"), "--problem", "tabletop"],
            cwd=proj,
            stderr=err,
            stdout=subprocess.DEVNULL,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            # a shell without job control starts background jobs with SIGINT ignored; the stage must see it
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        deadline = time.time() + 120
        while time.time() < deadline and "generate tabletop" not in log.read_text():
            time.sleep(0.2)
        assert "generate tabletop" in log.read_text(), "the stage never started solving"
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    assert proc.returncode != 0
    leftovers = [p for p in proj.rglob("*") if p.is_file() and p.name != "params.yaml"]
    assert leftovers == [], leftovers


def test_bad_params_stop_the_stage_with_the_key_named(tmp_path):
    proj = _project(tmp_path, n_train=-3)
    out = subprocess.run(
        [sys.executable, str(ROOT / "stages/generate.py"), "--problem", "tabletop"],
        cwd=proj,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode != 0
    assert "generate.tabletop.n_train" in out.stderr and "greater than or equal to 1" in out.stderr
    assert "Traceback" not in out.stderr  # the message only
    assert not (proj / "data").exists()


def test_a_corrupt_input_file_stops_a_stage_with_the_file_named(tmp_path):
    """runtime.run_stage: a bad input file ends a stage with the message only (exit code 1), naming the file."""
    proj = _project(tmp_path)
    (proj / "data/tabletop").mkdir(parents=True)
    (proj / "data/tabletop/normalisation.json").write_text('{"x_lo": [0.1,')
    out = subprocess.run(
        [sys.executable, str(ROOT / "stages/gt_violation.py"), "--problem", "tabletop"],
        cwd=proj,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1
    assert "data/tabletop/normalisation.json: not valid JSON" in out.stderr and "Traceback" not in out.stderr
    assert not (proj / "gt").exists()


def test_bad_data_files_are_refused_naming_what_is_wrong(small_data, tmp_path):
    from trajdiff.dataset.generate import DataError, load_split

    src = small_data["tabletop"]
    problem = get_problem("tabletop")
    with pytest.raises(DataError, match="not found"):
        load_split(problem, tmp_path / "nothing", "train")
    with pytest.raises(DataError, match="solutions.parquet: solutions of dimension 161 .* x_dim 81"):
        load_split(get_problem("tabletop", n_steps=40), src, "train")
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(src / "problems.parquet", bad / "problems.parquet")
    sols = pd.read_parquet(src / "solutions.parquet")
    probs = pd.read_parquet(src / "problems.parquet")
    row = sols.index[sols.problem_id.isin(probs.problem_id[probs.split == "train"])][0]
    sols.at[row, "x"] = [float("nan")] * problem.x_dim
    sols.to_parquet(bad / "solutions.parquet")
    with pytest.raises(DataError, match=f"bad/solutions.parquet: x of row {row} .*: non-finite numbers \\(1 such"):
        load_split(problem, bad, "train")
    sols.drop(columns="x").to_parquet(bad / "solutions.parquet")
    with pytest.raises(DataError, match="lacks columns \\['x'\\]"):
        load_split(problem, bad, "train")
    (bad / "solutions.parquet").write_bytes(b"PAR1 cut short")
    with pytest.raises(DataError, match="bad/solutions.parquet: not a readable Parquet file"):
        load_split(problem, bad, "train")


def test_sizes_group_is_the_old_keywords(tmp_path):
    from trajdiff.dataset.generate import GenerateSizes

    problem = get_problem("tabletop")
    kw = dict(n_train=2, n_val=0, n_test=1, starts=1, test_starts=1, seed=3, dedupe_tol=1e-3)
    m1, _ = generate(problem, SolverSpec("tabletop"), tmp_path / "kw", workers=1, progress=False, **kw)
    m2, _ = generate(
        problem, SolverSpec("tabletop"), tmp_path / "sizes", workers=1, progress=False, sizes=GenerateSizes(**kw)
    )
    assert _digest(tmp_path / "kw") == _digest(tmp_path / "sizes") and m1["n_solves"] == m2["n_solves"] == 3
    missing = {k: v for k, v in kw.items() if k != "dedupe_tol"}
    with pytest.raises(TypeError, match="dedupe_tol"):  # a size is still required
        generate(problem, SolverSpec("tabletop"), tmp_path / "x", workers=1, **missing)
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_tests'"):
        generate(problem, SolverSpec("tabletop"), tmp_path / "x", workers=1, n_tests=1, **kw)


def test_near_best_keeps_the_solutions_within_the_gap_of_their_instance_best():
    from trajdiff.dataset.generate import DataError, near_best_solutions

    sols = pd.DataFrame({"problem_id": [1, 1, 1, 2, 2], "objective": [10.0, 10.08, 12.0, 5.0, 5.06]})
    # instance 1: best 10, keeps <= 10.1 (10, 10.08); instance 2: best 5, keeps <= 5.05 (5 only)
    assert near_best_solutions(sols, 0.01, where="s").index.tolist() == [0, 1, 3]
    assert near_best_solutions(sols, 0.0, where="s").index.tolist() == [0, 3]
    assert len(near_best_solutions(sols, 0.5, where="s")) == 5
    with pytest.raises(ValueError, match="near_best must be"):
        near_best_solutions(sols, -0.01, where="s")
    with pytest.raises(DataError, match="no objective column"):
        near_best_solutions(sols.drop(columns="objective"), 0.01, where="s")


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_near_best_split_is_the_best_objective_rows_of_the_full_split(small_data, name):
    problem = get_problem(name)
    x, _, ids = load_split(problem, small_data[name], "train")
    xb, _, idb = load_split(problem, small_data[name], "train", near_best=0.0)
    assert set(idb) == set(ids) and len(xb) <= len(x)
    for pid in set(ids):  # the rows kept are those at the instance's least t_f (x[0] is the objective)
        np.testing.assert_array_equal(
            np.sort(xb[idb == pid, 0]), np.sort(x[ids == pid, 0][x[ids == pid, 0] == x[ids == pid, 0].min()])
        )
