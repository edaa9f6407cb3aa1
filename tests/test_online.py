"""Online solving: sample from a trained model, warm-start IPOPT, report distinct feasible optima."""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest
import torch
from conftest import BIN

from trajdiff.online import make_params, solve_online
from trajdiff.problems import get_problem

OBSTACLES = [[6.5, 6.5, 0.6], [7.5, 5.2, 0.5], [5.3, 7.6, 0.4], [8.0, 8.0, 0.3]]


def test_make_params_checks_its_input():
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    assert p.shape == (14,) and p[0] == 9 and p[-1] == 0.3
    with pytest.raises(ValueError, match="needs exactly 4 obstacles"):
        make_params(problem, goal=[9, 9], obstacles=OBSTACLES[:3])
    with pytest.raises(ValueError, match="needs --goal"):
        make_params(problem, obstacles=OBSTACLES)
    with pytest.raises(ValueError, match="fixed goals"):
        make_params(get_problem("twocar"), goal=[1, 1], obstacles=[[4, 4, 1], [6, 6, 1]])


@pytest.mark.slow
def test_solve_online_from_a_trained_model(project):
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    res = solve_online(
        problem,
        p,
        model_path=project["dir"] / "models/tabletop/constrained-0.pt",
        n_samples=6,
        sampler="ddim",
        ddim_steps=20,
    )
    assert res.n_candidates == 6 and res.candidates.shape == (6, problem.x_dim)
    assert res.optima, res.table()
    for o in res.optima:
        V = problem.violation(torch.as_tensor(o.x[None]), torch.as_tensor(p[None])).item()
        assert V < 1e-3 and o.objective == pytest.approx(o.x[0])
    objectives = [o.objective for o in res.optima]
    assert objectives == sorted(objectives) and len(set(np.round(objectives, 3))) == len(objectives)
    assert 0 < res.time_to_first_feasible_s <= res.total_s


def test_cli_solves_from_uniform_starts_and_rejects_bad_input(tmp_path):
    exe = str(BIN / "trajdiff")
    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    png = tmp_path / "sol.png"
    ok = subprocess.run(
        [
            exe,
            "solve",
            "--problem",
            "tabletop",
            "--goal",
            "9",
            "9",
            *obstacle_args,
            "--samples",
            "4",
            "--png",
            str(png),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ok.returncode == 0, ok.stderr
    assert "distinct optima" in ok.stdout and png.stat().st_size > 5000
    bad = subprocess.run(
        [exe, "solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args[:4]],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "needs exactly 4 obstacles" in bad.stderr
    missing = subprocess.run(
        [
            exe,
            "solve",
            "--problem",
            "tabletop",
            "--goal",
            "9",
            "9",
            *obstacle_args,
            "--model",
            str(tmp_path / "nope.pt"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert missing.returncode == 2 and "model file not found" in missing.stderr


@pytest.mark.parametrize(
    "goal, obstacles, needle",
    [
        ((12.0, 9.0), OBSTACLES, "off the table"),
        ((float("nan"), 9.0), OBSTACLES, "must be finite"),
        ((9.0, 9.0), [(5.0, 5.0, 0.5), *OBSTACLES[1:]], "covers the start (5.0, 5.0)"),
        ((9.0, 9.0), [(8.9, 9.0, 0.3), *OBSTACLES[1:]], "covers the goal (9.0, 9.0)"),
    ],
)
def test_make_params_names_what_is_wrong(goal, obstacles, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        make_params(get_problem("tabletop"), goal=goal, obstacles=obstacles)


def test_make_params_two_car_obstacle_on_a_car_start():
    with pytest.raises(ValueError, match=re.escape("covers the car 1 start (10.0, 10.0)")):
        make_params(get_problem("twocar"), obstacles=[(10.0, 10.0, 0.5), (5.0, 5.0, 0.5)])


@pytest.mark.parametrize(
    "flag, value",
    [("--samples", "0"), ("--samples", "-3"), ("--workers", "0"), ("--guidance", "nan"), ("--ddim-steps", "0")],
)
def test_cli_rejects_bad_counts_with_a_message(flag, value):
    from trajdiff.cli import main

    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    with pytest.raises(SystemExit) as err:
        main(["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args, flag, value])
    assert err.value.code == 2
