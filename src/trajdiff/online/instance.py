"""Online use: a new instance arrives; sample candidates, warm-start the solver, return distinct optima."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.config import SamplingParams, keyword_group, no_other_keywords
from trajdiff.modeling.models import load_trained
from trajdiff.modeling.sampler import RetrievalIndex, model_samples, nearest_samples, uniform_samples
from trajdiff.online.projection import PRECISIONS, project
from trajdiff.online.result import OnlineResult, Optimum, distinct_optima, plot_result
from trajdiff.problems import FEASIBLE_TOL, Normaliser, Problem, get_problem
from trajdiff.solving.parallel import SolverSpec
from trajdiff.solving.pool import SolverPool


@dataclass(frozen=True)
class LoadedModel:
    """A train-stage model loaded once, for many solve_online calls (a server or a robot loop) without reloading."""

    model: torch.nn.Module
    schedule: DDPMSchedule
    norm: Normaliser
    config: dict

    @classmethod
    def load(cls, path, problem: Problem, *, use_ema: bool = True) -> LoadedModel:
        """models.load_trained of a model file; raises what it raises (a wrong problem, an unsafe file).

        The weights are copied out of the memory-mapped file (about 2 ms): a long-lived model must not change, or
        crash, when someone overwrites its file in place (`cp new.pt model.pt`).
        """
        model, schedule, norm, config = load_trained(Path(path), problem, use_ema=use_ema)
        with torch.no_grad():
            for t in [*model.parameters(), *model.buffers()]:
                t.data = t.data.clone()
        return cls(model, schedule, norm, config)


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
    from trajdiff.problems.base import AGENT_RADIUS

    for i, (cx, cy, r) in enumerate(obs):
        for name, pt in problem.fixed_points(goal).items():
            if np.hypot(cx - pt[0], cy - pt[1]) < r + AGENT_RADIUS:
                raise ValueError(f"obstacle {i + 1} ({cx:g}, {cy:g}, r={r:g}) covers the {name}: no feasible path")
    return problem.params_from_user(goal=goal, obstacles=obs)


@dataclass(frozen=True)
class OnlineSampling:
    """The model's sampling in solve_online (see SamplingParams); unused for uniform guesses.

    Attributes:
        guidance: the CFG weight w; sampler: "ddpm", "ddim" or "dpmpp2m"; ddim_steps: their steps; use_ema: the
        EMA weights of a model file; precision: the denoiser's; guide: violation guidance of the last reverse steps,
        {"last_steps", "scale", "max_move"} (the ddpm sampler only; diffusion.guidance.ViolationGuidance), or None.
    """

    guidance: float = 4.0
    sampler: str = "ddpm"
    ddim_steps: int = 50
    use_ema: bool = True
    precision: str = "fp32"
    guide: dict | None = None


@dataclass(frozen=True)
class OnlineProjection:
    """The terminal projection of the candidates in solve_online (trajdiff.online.projection.project).

    Attributes:
        steps: Adam steps at most (0: no projection; the pipeline's params: 300); lr: Adam step size in the
        normalised box (> 0; the pipeline's params: 0.03); precision: "fp64" (the pipeline's
        time_to_solution.<problem>.project_precision: CasADi, row by row, the faster at a batch of k) or "fp32"
        (torch).
    """

    steps: int = 0
    lr: float = 0.03
    precision: str = "fp64"
    stall_window: int = 0  # projection.project's stall stop (0: off)
    stall_ratio: float = 0.5


@dataclass(frozen=True)
class UniformGuesses:
    """The uniform arm's candidates: guesses uniform in the physical box of `norm` (e.g. the data's normaliser)."""

    norm: Normaliser


@dataclass(frozen=True)
class Retrieval:
    """The retrieval arm's candidates: sampler.retrieval_index of the train split (built beforehand), its norm."""

    index: RetrievalIndex
    norm: Normaliser


PROJECTION_KEYWORDS = {"project_steps": "steps", "project_lr": "lr", "project_precision": "precision"}


def solve_online(
    problem: Problem,
    p: np.ndarray,
    *,
    model_path: Path | LoadedModel | None,
    n_samples: int = 16,
    workers: int = 1,
    seed: int = 0,
    dedupe_tol: float = 1e-3,
    threads: int = 1,
    sampling: OnlineSampling | None = None,
    projection: OnlineProjection | None = None,
    pool: SolverPool | None = None,
    solver: SolverSpec | None = None,
    **keywords,
) -> OnlineResult:
    """Sample n candidates (or uniform guesses when model_path is None) and warm-start the solver from each.

    The steps are run_instance's (instance -> draw_candidates -> refine -> solve_candidates, the path Table 3
    times), then distinct_optima and the candidates' feasibility before any solve. With project_steps > 0 the
    candidates first take the terminal projection (`trajdiff.online.projection.project`: Adam on V in the model's
    normalised box, or the problem's default box for uniform guesses); project_steps == 0 is the plain call, bit
    for bit. The solves run in `pool` (a SolverPool built beforehand: `trajdiff solve` and Table 3 start it before
    the clock), or else in one built for this call with `workers` processes (1: in this process, the solver built
    at the first solve; more: processes started at the first solves, inside the clock).

    Args:
        problem: the problem; p: the instance's parameters [P] (see make_params).
        model_path: a train-stage model file, a LoadedModel (no loading in the call: load_s == 0; its weights are
            the ones it was loaded with, whatever use_ema says), None (uniform guesses), UniformGuesses or Retrieval.
        n_samples: candidates; workers: solver processes without a pool; seed: the sampling's; threads: torch
            intra-op threads.
        dedupe_tol: two feasible solutions whose objectives differ by less are one optimum.
        sampling: OnlineSampling, or its fields as keywords (guidance, sampler, ddim_steps, use_ema, precision, guide).
        projection: OnlineProjection, or its fields as the keywords project_steps, project_lr, project_precision.
        solver: the solver of every candidate (default: the pool's first spec, else IPOPT's defaults).
    Returns:
        OnlineResult; its times are wall seconds from the call's start (model loading included).
    Raises:
        ValueError: project_steps < 0, project_lr not a positive number, or project_precision not fp32 / fp64.
        TypeError: an unknown keyword.
    """
    sampling = keyword_group(OnlineSampling, sampling, keywords)
    projection = keyword_group(OnlineProjection, projection, keywords, rename=PROJECTION_KEYWORDS)
    no_other_keywords(keywords, "solve_online")
    _check_projection(projection)
    torch.set_num_threads(threads)
    spec = solver or (pool.specs[0] if pool is not None else SolverSpec.for_problem(problem))
    t0 = time.perf_counter()
    own = pool is None
    pool = SolverPool([spec], workers=workers, warm_up=False) if own else pool
    try:
        run = run_instance(problem, p, model_path, k=n_samples, seed=seed, sampling=sampling,
                           projection=projection, pool=pool, spec=spec, t0=t0)  # fmt: skip
    finally:
        if own:
            pool.close()
    return _online_result(problem, p, run, t0=t0, dedupe_tol=dedupe_tol, projection=projection,
                          guide=_model_guide(model_path, sampling.guide))  # fmt: skip


def _online_result(problem: Problem, p, run: InstanceRun, *, t0: float, dedupe_tol: float, projection, guide):
    """solve_online's OnlineResult of one run_instance: its distinct optima, times from t0 (now: the total),
    the projection's settings and cost when it ran, and the candidates' feasibility before any solve."""
    found = [(when, r) for when, _, r in run.found]
    optima, first = distinct_optima(problem, p, found, dedupe_tol)
    n_conv = sum(1 for _, r in found if r.success)
    result = OnlineResult(
        optima, len(run.x), n_conv, run.sample_s, time.perf_counter() - t0, first, candidates=run.x, load_s=run.load_s
    )
    if run.projection is not None:
        result.project_steps, result.project_lr = projection.steps, projection.lr
        result.project_s = run.ready_s - run.sample_s
    _before_solve(result, problem, p, run.projection, guide)
    return result


@dataclass(frozen=True)
class InstanceRun:
    """What run_instance did for one instance; its times are seconds from the instance's arrival (t0).

    Attributes:
        x: the starts handed to the solver, physical [k, D] (the refined candidates when there was a refinement);
        projection: the refinement's ProjectionResult (None without one); found: [(seconds to the solve's end,
        candidate index, SolveResult)] in finishing order; load_s: loading a model file (part of sample_s);
        sample_s, ready_s: when the candidates were drawn, and refined.
    """

    x: np.ndarray
    projection: object
    found: list
    load_s: float
    sample_s: float
    ready_s: float


@dataclass(frozen=True)
class OnlineRanking:
    """Draw `draw` candidates, refine them, solve only the `solve` lowest of t_f + penalty * V (config.RankRule)."""

    draw: int
    solve: int
    penalty: float


def candidate_violation(problem: Problem, p, x: np.ndarray, proj) -> np.ndarray:
    """V [n] of the candidates x [n, D] of instance p [P] before any solve: the refinement's (proj), else computed."""
    if proj is not None:
        return np.asarray(proj.violation, float)
    with torch.no_grad():
        return problem.violation(torch.as_tensor(x), torch.as_tensor(np.repeat(p[None], len(x), 0))).numpy()


def rank_candidates(problem: Problem, p, x: np.ndarray, proj, rank: OnlineRanking) -> np.ndarray:
    """The indices of the rank.solve lowest scores t_f + penalty * V of the refined candidates x [n, D] (V after
    the refinement `proj`, else of x itself), best first; ties keep the draw's order."""
    v = candidate_violation(problem, p, x, proj)
    return np.argsort(x[:, 0] + rank.penalty * v, kind="stable")[: rank.solve]


def run_instance(problem: Problem, p, source, *, k: int, seed: int, sampling: OnlineSampling,
                 projection: OnlineProjection, pool: SolverPool, spec: SolverSpec, t0: float | None = None,
                 rank: OnlineRanking | None = None) -> InstanceRun:  # fmt: skip
    """One instance as a user meets it: draw_candidates -> refine -> (rank) -> solve_candidates, the clock from t0.

    The one path of `trajdiff solve` (solve_online) and of Table 3 (time_to_solution.run_table).
    Args:
        p: the instance [P]; source: see solve_online's model_path; k: candidates (with `rank`: rank.draw are
        drawn and rank.solve of them solved); seed: the draw's; pool, spec: the solver processes and the solver;
        t0: the instance's arrival (default: now).
    Returns:
        InstanceRun; its x are the candidates solved.
    """
    t0 = time.perf_counter() if t0 is None else t0
    x0, norm, load_s = draw_candidates(problem, p, source, rank.draw if rank else k, seed, sampling)
    sample_s = time.perf_counter() - t0
    proj = refine(problem, norm, p, x0, projection)
    x0 = x0 if proj is None else proj.x
    if rank is not None:
        x0 = x0[rank_candidates(problem, p, x0, proj, rank)]
    ready_s = time.perf_counter() - t0
    return InstanceRun(x0, proj, solve_candidates(pool, spec, p, x0, t0), load_s, sample_s, ready_s)


def _model_guide(model_path, guide: dict | None) -> dict | None:
    """The violation guidance the candidates were drawn with: a model's with last_steps > 0, else None."""
    model = model_path is not None and not isinstance(model_path, (UniformGuesses, Retrieval))
    return guide if model and bool(guide) and guide.get("last_steps", 0) > 0 else None


def _check_projection(projection: OnlineProjection) -> None:
    if projection.steps < 0 or not (projection.lr > 0 and np.isfinite(projection.lr)):
        raise ValueError(
            f"project_steps must be >= 0 and project_lr a positive number, got {projection.steps}, {projection.lr}"
        )
    if projection.precision not in PRECISIONS:
        raise ValueError(f"project_precision must be one of {list(PRECISIONS)}, got {projection.precision!r}")


def draw_candidates(problem: Problem, p, model_path, n_samples: int, seed: int, sampling: OnlineSampling):
    """The instance's candidates, physical [n_samples, D]: uniform guesses, retrieved solutions or model samples.

    Args:
        p: the instance [P]; model_path: see solve_online; seed: the draw's (torch.Generator seed).
    Returns:
        (candidates, the normaliser of the box they live in, the wall seconds of loading the model file).
    """
    t0, gen = time.perf_counter(), torch.Generator().manual_seed(seed)
    if model_path is None or isinstance(model_path, UniformGuesses):
        norm = problem.normaliser() if model_path is None else model_path.norm
        return uniform_samples(problem, norm, 1, n_samples, gen), norm, 0.0
    if isinstance(model_path, Retrieval):
        x0 = nearest_samples(problem, model_path.norm, model_path.index, p[None], n_samples)[0]
        return x0, model_path.norm, 0.0
    loaded = (
        model_path
        if isinstance(model_path, LoadedModel)
        else LoadedModel.load(model_path, problem, use_ema=sampling.use_ema)
    )
    load_s = 0.0 if loaded is model_path else time.perf_counter() - t0
    cfg = SamplingParams(
        guidance={problem.name: sampling.guidance},
        rescale=0.0,
        sampler=sampling.sampler,
        ddim_steps=sampling.ddim_steps,
        use_ema=sampling.use_ema,
        batch_size=max(n_samples, 1),
        seed=seed,
        precision=sampling.precision,
    )
    x0, _ = model_samples(
        problem,
        loaded.model,
        loaded.schedule,
        loaded.norm,
        p[None],
        n_samples=n_samples,
        prediction=loaded.config["model"]["prediction"],
        cfg=cfg,
        generator=gen,
        progress=False,
        guide=sampling.guide,
    )
    return x0, loaded.norm, load_s


def instance_engine(precision: str) -> str:
    """project()'s engine of the per-instance projection: CasADi for fp64 (the faster at a batch of k), torch else."""
    return "casadi" if precision == "fp64" else "torch"


def refine(problem: Problem, norm: Normaliser, p, x0, projection: OnlineProjection):
    """The candidates' terminal projection (a ProjectionResult; x0 physical [k, D], p [P]), or None (steps == 0)."""
    if projection.steps == 0:
        return None
    return project(
        problem,
        norm,
        x0,
        np.repeat(p[None], len(x0), 0),
        steps=projection.steps,
        lr=projection.lr,
        precision=projection.precision,
        stall_window=projection.stall_window,
        stall_ratio=projection.stall_ratio,
        engine=instance_engine(projection.precision),
    )


def solve_candidates(pool: SolverPool, spec: SolverSpec, p, x0, t0: float) -> list[tuple[float, int, object]]:
    """A solve from each candidate (x0 physical [k, D], p [P]) in a pool built beforehand, with solver `spec`.

    Returns:
        [(wall seconds since t0 when it finished, the candidate's index, its SolveResult)], in finishing order.
    """
    return pool.solve([(spec, p, x) for x in x0], t0)


def _before_solve(result: OnlineResult, problem: Problem, p, proj, guide: dict | None) -> None:
    """The candidates' V and feasibility before any solve, into result (with a projection or a guidance)."""
    if proj is None and not guide:
        return
    v = candidate_violation(problem, p, result.candidates, proj)
    n_ok = int((v < FEASIBLE_TOL).sum())
    result.guide = dict(guide) if guide else None
    result.candidate_violation, result.n_feasible_before_solve = v, n_ok
    result.time_to_first_feasible_candidate_s = result.sample_s + result.project_s if n_ok else None


__all__ = [
    "LoadedModel",
    "OnlineProjection",
    "OnlineRanking",
    "OnlineResult",
    "OnlineSampling",
    "Optimum",
    "Retrieval",
    "distinct_optima",
    "UniformGuesses",
    "get_problem",
    "make_params",
    "plot_result",
    "run_instance",
    "solve_candidates",
    "solve_online",
]
