"""Online use: a new instance arrives; sample candidates, warm-start the solver, return distinct optima."""

from __future__ import annotations

import multiprocessing as mp
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .config import SamplingParams
from .models import load_trained
from .problems import FEASIBLE_TOL, Problem, get_problem
from .sampler import model_samples, uniform_samples
from .solve import SolverSpec, _init_worker, _solve_chunk


@dataclass
class Optimum:
    """One distinct locally optimal solution found online."""

    x: np.ndarray
    objective: float
    violation: float
    found_after_s: float  # wall seconds from the call's start (sampling included)


@dataclass
class OnlineResult:
    optima: list[Optimum]
    n_candidates: int
    n_converged: int
    sample_s: float
    total_s: float
    time_to_first_feasible_s: float | None
    candidates: np.ndarray = field(repr=False, default=None)

    def table(self) -> str:
        lines = [f"{'#':>3s} {'t_f (objective)':>16s} {'violation':>10s} {'found after s':>14s}"]
        for i, o in enumerate(self.optima):
            lines.append(f"{i:3d} {o.objective:16.4f} {o.violation:10.2e} {o.found_after_s:14.3f}")
        first = "none" if self.time_to_first_feasible_s is None else f"{self.time_to_first_feasible_s:.3f} s"
        lines.append(
            f"{len(self.optima)} distinct optima from {self.n_converged}/{self.n_candidates} converged starts; "
            f"sampling {self.sample_s:.3f} s, first feasible after {first}, total {self.total_s:.3f} s"
        )
        return "\n".join(lines)


def make_params(problem: Problem, *, goal=None, obstacles) -> np.ndarray:
    """The parameter vector p of an instance given in physical units (tabletop needs a goal).

    Raises:
        ValueError: naming what is wrong: a count, a non-finite number, a radius <= 0, a tabletop goal off
            the table, or an obstacle (inflated by the agent radius) that covers a start or a goal.
    """
    obs = np.asarray(obstacles, float).reshape(-1, 3)
    if obs.shape[0] != problem.n_obstacles:
        raise ValueError(f"{problem.name} needs exactly {problem.n_obstacles} obstacles (x y r), got {obs.shape[0]}")
    if not np.isfinite(obs).all() or (goal is not None and not np.isfinite(np.asarray(goal, float)).all()):
        raise ValueError("goal and obstacles must be finite numbers (got NaN or inf)")
    if (obs[:, 2] <= 0).any():
        raise ValueError("obstacle radii must be positive")
    problem.check_goal(goal)
    from .problems.base import AGENT_RADIUS

    for i, (cx, cy, r) in enumerate(obs):
        for name, pt in problem.fixed_points(goal).items():
            if np.hypot(cx - pt[0], cy - pt[1]) < r + AGENT_RADIUS:
                raise ValueError(f"obstacle {i + 1} ({cx:g}, {cy:g}, r={r:g}) covers the {name}: no feasible path")
    return problem.params_from_user(goal=goal, obstacles=obs)


def solve_online(
    problem: Problem,
    p: np.ndarray,
    *,
    model_path: Path | None,
    n_samples: int = 16,
    workers: int = 1,
    guidance: float = 4.0,
    sampler: str = "ddpm",
    ddim_steps: int = 50,
    use_ema: bool = True,
    seed: int = 0,
    dedupe_tol: float = 1e-3,
    threads: int = 1,
    precision: str = "fp32",
) -> OnlineResult:
    """Sample n candidates (or uniform guesses when model_path is None) and warm-start IPOPT from each.

    With workers == 1 the solves run in this process, in order (no start-up cost); with more,
    in a process pool and the first feasible solution is taken as soon as any solve finishes.
    """
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    if model_path is None:
        x0 = uniform_samples(problem, problem.normaliser(), 1, n_samples, gen)
        sample_s = time.perf_counter() - t0
    else:
        model, schedule, norm, config = load_trained(Path(model_path), problem, use_ema=use_ema)
        cfg = SamplingParams(
            guidance={problem.name: guidance},
            rescale=0.0,
            sampler=sampler,
            ddim_steps=ddim_steps,
            use_ema=use_ema,
            batch_size=max(n_samples, 1),
            seed=seed,
            precision=precision,
        )
        x0, _ = model_samples(
            problem,
            model,
            schedule,
            norm,
            p[None],
            n_samples=n_samples,
            prediction=config["model"]["prediction"],
            cfg=cfg,
            generator=gen,
            progress=False,
        )
        sample_s = time.perf_counter() - t0
    found: list[tuple[float, object]] = []
    if workers == 1:
        solver = problem.build_solver()
        for x in x0:
            r = solver.solve(p, x)
            found.append((time.perf_counter() - t0, r))
    else:
        spec = SolverSpec.for_problem(problem)
        with ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_init_worker, initargs=(spec,)
        ) as pool:
            futures = {pool.submit(_solve_chunk, [(p, x)]) for x in x0}
            while futures:
                done, futures = wait(futures, return_when=FIRST_COMPLETED)
                found += [(time.perf_counter() - t0, f.result()[0]) for f in done]
    optima, first = [], None
    with torch.no_grad():
        for when, r in sorted(found, key=lambda item: item[0]):
            if not r.success:
                continue
            v = float(problem.violation(torch.as_tensor(r.x[None]), torch.as_tensor(p[None])))
            if v >= FEASIBLE_TOL:
                continue
            first = when if first is None else first
            # Time-optimal controls are rarely unique (an unsaturated axis has slack), so two
            # solutions are one local optimum when their objectives agree to dedupe_tol.
            if all(abs(o.objective - r.x[0]) >= dedupe_tol for o in optima):
                optima.append(Optimum(r.x, float(r.x[0]), v, when))
    n_conv = sum(1 for _, r in found if r.success)
    optima.sort(key=lambda o: o.objective)
    return OnlineResult(optima, len(x0), n_conv, sample_s, time.perf_counter() - t0, first, candidates=x0)


def plot_result(problem: Problem, p: np.ndarray, result: OnlineResult, path: Path) -> Path:
    """PNG: candidates (thin grey) and the distinct optima (coloured) on the instance."""
    from .io import new_figure, save_figure

    fig = new_figure(figsize=(5, 5))
    ax = fig.add_subplot()
    if problem.draws_candidates:
        problem.plot(ax, p, result.candidates, colors=["0.6"], alpha=0.3)
        problem.plot(
            ax,
            p,
            np.stack([o.x for o in result.optima]) if result.optima else None,
            colors=["tab:blue", "tab:orange", "tab:green", "tab:purple"],
            alpha=1.0,
        )
    else:
        problem.plot(ax, p, np.stack([o.x for o in result.optima]) if result.optima else None, alpha=1.0)
    ax.set_title(
        f"{len(result.optima)} optima, best t_f = {result.optima[0].objective:.3f}"
        if result.optima
        else "no feasible solution"
    )
    return save_figure(fig, path)


__all__ = ["OnlineResult", "Optimum", "get_problem", "make_params", "plot_result", "solve_online"]
