"""Online solving: sample from a trained model, warm-start IPOPT, report distinct feasible optima."""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest
import torch
from conftest import BIN

from trajdiff.modeling.sampler import uniform_samples
from trajdiff.online import instance as online
from trajdiff.online.instance import make_params, solve_online
from trajdiff.problems import FEASIBLE_TOL, get_problem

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
    assert 0 < res.load_s < res.sample_s


@pytest.mark.slow
def test_a_loaded_model_gives_the_same_candidates_without_loading(project):
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    path = project["dir"] / "models/tabletop/constrained-0.pt"
    kw = dict(n_samples=3, sampler="ddim", ddim_steps=5, seed=1, project_steps=10)
    loaded = online.LoadedModel.load(path, problem)
    cold, warm = solve_online(problem, p, model_path=path, **kw), solve_online(problem, p, model_path=loaded, **kw)
    np.testing.assert_array_equal(warm.candidates, cold.candidates)
    assert cold.load_s > 0 and warm.load_s == 0.0 and "model loading 0.000 s" in warm.table()


@pytest.mark.slow
def test_a_loaded_model_keeps_its_weights_when_its_file_is_overwritten_in_place(project, tmp_path):
    """LoadedModel owns its weights: the model file is memory-mapped while loading, not while serving."""
    import shutil

    problem = get_problem("tabletop")
    path = shutil.copy(project["dir"] / "models/tabletop/constrained-0.pt", tmp_path / "m.pt")
    loaded = online.LoadedModel.load(path, problem)
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(4, problem.x_dim, generator=g), torch.rand(4, problem.cond_dim, generator=g)
    t = torch.tensor([0, 10, 20, 30])
    with torch.no_grad():
        before = loaded.model(x, t, y)
        size = path.stat().st_size
        with open(path, "r+b") as f:  # what `cp other.pt m.pt` does to the inode: new bytes in the same file
            f.write(bytes(size))
        assert torch.equal(loaded.model(x, t, y), before)


@pytest.mark.slow
def test_solve_online_with_guidance_reports_feasibility_before_any_solve(project):
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    guide = {"last_steps": 5, "scale": 1.0, "max_move": 0.05}
    model = project["dir"] / "models/tabletop/constrained-0.pt"
    res = solve_online(problem, p, model_path=model, n_samples=4, guide=guide)
    with torch.no_grad():
        v = problem.violation(torch.as_tensor(res.candidates), torch.as_tensor(np.repeat(p[None], 4, 0))).numpy()
    np.testing.assert_allclose(res.candidate_violation, v, rtol=1e-12)
    n_ok = int((v < FEASIBLE_TOL).sum())
    assert res.guide == guide and res.n_feasible_before_solve == n_ok and res.project_steps == 0
    assert f"before any solve: {n_ok}/4 candidates feasible (V < 0.001) after the guidance (last 5 steps" in res.table()
    if n_ok:  # no projection: the candidates are ready when the sampling ends
        assert res.time_to_first_feasible_candidate_s == pytest.approx(res.sample_s)
    plain = solve_online(problem, p, model_path=model, n_samples=4)  # no guidance: the raw samples are not checked
    assert plain.guide is None and plain.n_feasible_before_solve is None and "before any solve" not in plain.table()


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
    [
        ("--samples", "0"),
        ("--samples", "-3"),
        ("--workers", "0"),
        ("--guidance", "nan"),
        ("--ddim-steps", "0"),
        ("--project-steps", "-1"),
        ("--project-steps", "1.5"),
        ("--project-lr", "0"),
        ("--project-lr", "-0.1"),
        ("--project-lr", "inf"),
        ("--guide-steps", "-2"),
        ("--guide-scale", "0"),
        ("--guide-max-move", "nan"),
    ],
)
def test_cli_rejects_bad_counts_with_a_message(flag, value, capsys):
    from trajdiff.cli import main

    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    with pytest.raises(SystemExit) as err:
        main(["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args, flag, value])
    assert err.value.code == 2
    stderr = capsys.readouterr().err
    assert f"argument {flag}: expected" in stderr and "Traceback" not in stderr


def test_cli_names_a_file_that_is_not_a_model_and_a_run_that_does_not_exist(tmp_path, capsys):
    from trajdiff.cli import main

    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    (tmp_path / "solutions.parquet").write_bytes(b"PAR1" + bytes(64))
    argv = ["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args, "--png", ""]
    assert main([*argv, "--model", str(tmp_path / "solutions.parquet")]) == 2
    assert "solutions.parquet: refused to load: not a weights-only torch file" in capsys.readouterr().err
    assert main([*argv, "--model", "runs:/0123456789abcdef/model/x.pt"]) == 2
    assert "cannot download runs:/0123456789abcdef/model/x.pt" in capsys.readouterr().err


def _uniform_starts(problem, n: int, seed: int = 0) -> np.ndarray:
    """The uniform candidates solve_online draws (model_path=None) with this seed."""
    return uniform_samples(problem, problem.normaliser(), 1, n, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("steps", [10, 300])  # 10: none feasible yet on this instance; 300: the pipeline's
def test_solve_online_projects_uniform_candidates_and_reports_feasibility_before_any_solve(steps):
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    res = solve_online(problem, p, model_path=None, n_samples=4, project_steps=steps, project_lr=0.03)
    raw = _uniform_starts(problem, 4)
    with torch.no_grad():
        v_raw = problem.violation(torch.as_tensor(raw), torch.as_tensor(np.repeat(p[None], 4, 0))).numpy()
        v = problem.violation(torch.as_tensor(res.candidates), torch.as_tensor(np.repeat(p[None], 4, 0))).numpy()
    assert res.candidates.shape == raw.shape and not np.array_equal(res.candidates, raw)  # solved from projected
    np.testing.assert_allclose(res.candidate_violation, v, rtol=1e-9, atol=1e-14)  # the projection's: CasADi's V
    assert (v < v_raw).all() and res.project_steps == steps and res.project_lr == 0.03 and res.project_s > 0
    n_ok = int((v < FEASIBLE_TOL).sum())
    assert res.n_feasible_before_solve == n_ok
    assert (n_ok == 0) == (steps == 10)  # both branches of the report are exercised
    if n_ok:
        assert res.time_to_first_feasible_candidate_s == pytest.approx(res.sample_s + res.project_s)
        assert all(res.time_to_first_feasible_candidate_s < o.found_after_s for o in res.optima)  # no solve yet
        assert f"before any solve: {n_ok}/4 candidates feasible" in res.table()
    else:
        assert res.time_to_first_feasible_candidate_s is None
        assert "before any solve: 0/4 candidates feasible" in res.table() and "candidate after none" in res.table()
    with pytest.raises(ValueError, match="project_steps must be >= 0"):
        solve_online(problem, p, model_path=None, n_samples=1, project_steps=-1)
    with pytest.raises(ValueError, match=r"project_precision must be one of \['fp64', 'fp32'\], got 'bf16'"):
        solve_online(problem, p, model_path=None, n_samples=1, project_steps=0, project_precision="bf16")


def test_solve_online_without_projection_is_the_plain_call(monkeypatch):
    """project_steps=0 never calls the projection: the starts are the raw uniform draws, the optima their solves."""
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)

    def _no_projection(*args, **kwargs):
        raise AssertionError("project() called with project_steps=0")

    monkeypatch.setattr(online, "project", _no_projection)
    res = solve_online(problem, p, model_path=None, n_samples=4, project_steps=0, project_lr=0.5)
    raw = _uniform_starts(problem, 4)
    assert np.array_equal(res.candidates, raw)
    solver = problem.build_solver()
    direct = [solver.solve(p, x) for x in raw]
    assert res.n_converged == sum(r.success for r in direct)
    assert {round(o.objective, 9) for o in res.optima} <= {round(float(r.x[0]), 9) for r in direct if r.success}
    assert res.optima and all(any(np.array_equal(o.x, r.x) for r in direct) for o in res.optima)
    assert (res.project_steps, res.project_s, res.candidate_violation) == (0, 0.0, None)
    assert res.n_feasible_before_solve is None and res.time_to_first_feasible_candidate_s is None
    assert "before any solve" not in res.table()


def test_cli_prints_the_feasibility_before_any_solve(capsys):
    from trajdiff.cli import main

    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    argv = ["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args, "--samples", "2", "--png", ""]
    assert main([*argv, "--project-steps", "300", "--project-lr", "0.03"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"before any solve: [0-2]/2 candidates feasible .* \(300 Adam steps at most, lr 0.03", out)
    assert "distinct optima from" in out


@pytest.mark.parametrize("extra", [[], ["--model", "some.pt", "--sampler", "ddim"]])
def test_cli_refuses_guidance_without_a_model_or_with_ddim(extra, tmp_path, caplog):
    from trajdiff.cli import main

    if extra:
        (tmp_path / "some.pt").write_bytes(b"")
        extra = ["--model", str(tmp_path / "some.pt"), *extra[2:]]
    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    code = main(["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args, "--guide-steps", "20", *extra])
    assert code == 2 and "--guide-steps needs a model" in caplog.text


def test_option_groups_are_the_old_keywords():
    """OnlineProjection / OnlineSampling stand for project_* and the sampling keywords; typos are errors."""
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    old = solve_online(problem, p, model_path=None, n_samples=2, project_steps=5, project_lr=0.05, seed=2)
    new = solve_online(
        problem,
        p,
        model_path=None,
        n_samples=2,
        seed=2,
        projection=online.OnlineProjection(steps=5, lr=0.05),
        sampling=online.OnlineSampling(guidance=1.0),  # unused for uniform guesses
    )
    np.testing.assert_array_equal(old.candidates, new.candidates)
    assert (old.project_steps, old.project_lr) == (new.project_steps, new.project_lr) == (5, 0.05)
    with pytest.raises(TypeError, match="unexpected keyword argument 'steps'"):  # only the old project_* names
        solve_online(problem, p, model_path=None, n_samples=1, steps=5)


def test_the_cli_defaults_are_table3s_recipe():
    """recipe_for: Table 3's arm for the request, from the default profile (values of profiles/default.yaml)."""
    from trajdiff.cli import recipe_for
    from trajdiff.infra.config import render_profile, validate

    params = validate(render_profile("default"))
    tabletop, twocar = get_problem("tabletop"), get_problem("twocar")
    r = recipe_for(params, tabletop, "constrained")  # the tabletop's val choice: raw candidates, DDIM 2
    assert (r.arm, r.samples, r.workers, r.sampler, r.ddim_steps) == ("constrained", 4, 2, "ddim", 2)
    assert (r.guidance, r.project_steps, r.solver, r.max_iter) == (4.0, 0, "ipopt", 500)
    proj = recipe_for(params, tabletop, "constrained", project=True)
    assert (proj.arm, proj.project_steps, proj.project_lr, proj.solver) == ("constrained_proj", 300, 0.03, "ipopt_mu3")
    u = recipe_for(params, twocar, "uniform")  # the two-car projects (time_to_solution.twocar.project)
    assert (u.arm, u.project_steps, u.solver, u.guidance, u.ddim_steps) == ("uniform_proj", 200, "ipopt", 0.0, 5)
    assert recipe_for(params, twocar, "vanilla", project=False).arm == "vanilla"
    only_tabletop = params.model_copy(update={"problems": ("tabletop",)})  # twocar not configured: plain defaults
    plain = recipe_for(only_tabletop, twocar, "uniform", project=True)
    assert (plain.arm, plain.samples, plain.workers, plain.sampler, plain.project_steps) == ("", 16, 1, "ddpm", 0)


def test_the_cli_runs_the_recipe_and_prints_the_first_and_the_best(capsys, caplog):
    from trajdiff.cli import main

    obstacle_args = sum((["--obstacle", *map(str, o)] for o in OBSTACLES), [])
    argv = ["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacle_args, "--png", "", "--workers", "1"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "the recipe of uniform (params): 4 candidates" in caplog.text and "solver ipopt on 1" in caplog.text
    assert "before any solve" not in out  # the tabletop recipe does not project
    assert re.search(r"first feasible after [0-9.]+ s, the best \(t_f [0-9.]+\) after [0-9.]+ s", out)
    assert main([*argv, "--project-steps", "300"]) == 0 and "the recipe of uniform_proj" in caplog.text
    assert re.search(
        r"before any solve: [0-4]/4 candidates feasible .* \(300 Adam steps at most", capsys.readouterr().out
    )
    assert main([*argv, "--solver", "snopt"]) == 2 and "--solver snopt: not in solver.settings" in caplog.text
    assert main([*argv, "--params", "nope.yaml"]) == 2 and "params file not found: nope.yaml" in caplog.text
