"""Table 3, time to solution (spec 6b): test instances one at a time, each arm's k candidates solved in a pool."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from trajdiff.arms import get_arm, label, ordered, root
from trajdiff.evaluation.bootstrap import json_float
from trajdiff.infra.config import Params
from trajdiff.online.instance import (
    LoadedModel,
    OnlineProjection,
    OnlineRanking,
    OnlineSampling,
    Retrieval,
    UniformGuesses,
    run_instance,
)
from trajdiff.problems import FEASIBLE_TOL, Problem
from trajdiff.solving.parallel import SolverSpec
from trajdiff.solving.pool import SolverPool

BUDGETS_S = (0.02, 0.05)  # the gap-at-budget statistics: 20 ms and 50 ms
WITHIN = 0.01  # "within 1 % of the best known": relative gap <= 0.01
METRICS = ("t_first_feasible_s", "t_within_1pct_s", "gap_at_20ms", "gap_at_50ms")


@dataclass(frozen=True)
class ArmRun:
    """One arm of Table 3: its candidates' source per model seed, their refinement and the arm's solver.

    Attributes:
        name: the arm (trajdiff.arms); sources: model seed -> a LoadedModel, UniformGuesses or Retrieval (online's
        candidate sources; an arm without a model has one, under seed 0); sampling: the model's sampling (unused
        otherwise); projection: the terminal projection (steps 0: none); spec, setting: the solver and its name;
        rank: the arm's rank rule (time_to_solution.<problem>.rank), None: its k candidates are solved.
    """

    name: str
    sources: dict
    sampling: OnlineSampling
    projection: OnlineProjection
    spec: SolverSpec
    setting: str = "ipopt"
    rank: OnlineRanking | None = None


def prepare_arms(
    problem: Problem, params: Params, names, solvers: dict, *, norm, index, model_dir: Path, k: int
) -> dict[str, ArmRun]:
    """Every arm of the table ready before the first instance: models loaded, precision resolved, index built.

    Args:
        names: the arms; solvers: arm -> (setting name, SolverSpec) (warmstart.arm_solvers); norm: the data's
            normaliser; index: sampler.retrieval_index of the train split (None without a retrieval arm);
            model_dir: models/<problem> (<arm>-<seed>.pt); k: candidates per instance (the sampling batch).
    """
    from trajdiff.modeling.sampler import check_retrieval, sampling_precision

    name, s = problem.name, params.sampling
    tts = params.time_to_solution.get(name)
    out, loaded = {}, {}  # loaded: model file -> (LoadedModel, its resolved precision), one load per file
    for arm in ordered(names):
        raw = root(arm)
        sampling, projection = arm_recipe(params, name, arm)
        rule = tts.rank.get(arm) if tts else None
        rank = OnlineRanking(rule.draw, rule.solve, rule.penalty) if rule else None
        source = get_arm(raw).source
        if source == "model":
            for seed in params.seeds:
                path = model_dir / f"{raw}-{seed}.pt"
                if path not in loaded:
                    model = LoadedModel.load(path, problem, use_ema=s.use_ema)
                    cfg = s.model_copy(
                        update={"batch_size": k, "sampler": sampling.sampler, "ddim_steps": sampling.ddim_steps}
                    )
                    loaded[path] = model, sampling_precision(cfg, problem, model.model, rows=k).precision
            sources = {seed: loaded[model_dir / f"{raw}-{seed}.pt"][0] for seed in params.seeds}
            precision = loaded[model_dir / f"{raw}-{params.seeds[0]}.pt"][1]
            sampling = dataclasses.replace(sampling, precision=precision)
        elif source == "retrieval":  # enough neighbours for k (or the rank rule's draw): refused here, not in a clock
            check_retrieval(problem, index, rank.draw if rank else k)
            sources = {0: Retrieval(index, norm)}
        else:
            sources = {0: UniformGuesses(norm)}
        setting, spec = solvers[arm]
        out[arm] = ArmRun(arm, sources, sampling, projection, spec, setting, rank)
    return out


def arm_recipe(params: Params, problem_name: str, arm: str) -> tuple[OnlineSampling, OnlineProjection]:
    """An arm's sampling and refinement as Table 3 runs them (and `trajdiff solve` by default).

    The sampler and its steps are time_to_solution.<problem>'s (else the sampling section's), the CFG weight and
    EMA choice the sampling section's, the violation guidance its problem's entry for a guided arm (else none),
    and the projection the problem's projection params for a refine arm (else steps 0), in the arithmetic of
    time_to_solution.<problem>.project_precision (fp64: CasADi, row by row). The sampling precision is fp32 here;
    prepare_arms resolves a model's own (sampler.sampling_precision at batch k).
    """
    s, tp = params.sampling, params.time_to_solution.get(problem_name)
    chain = [arm]
    while get_arm(chain[-1]).base:
        chain.append(get_arm(chain[-1]).base)
    guided = any(get_arm(a).source == "guided" for a in chain)
    guide = s.violation_guidance[problem_name].model_dump() if guided else None
    sampler = (tp.sampler if tp else None) or s.sampler
    steps = (tp.steps if tp else None) or s.ddim_steps
    proj = params.projection.for_problem(problem_name)
    projection = OnlineProjection(
        steps=proj.steps if get_arm(arm).source == "refine" else 0,
        lr=proj.lr,
        precision=tp.project_precision if tp else proj.precision,
        stall_window=proj.stall_window,
        stall_ratio=proj.stall_ratio,
    )
    return OnlineSampling(s.guidance[problem_name], sampler, steps, s.use_ema, "fp32", guide), projection


def draw_seed(sampling_seed: int, model_seed: int, problem_id: int) -> int:
    """The torch seed of one (model seed, instance)'s candidates: each run of the table draws its own noise."""
    return sampling_seed * 1_000_003 + model_seed * 7_919 + int(problem_id) * 104_729


def run_table(
    problem: Problem,
    pool: SolverPool,
    arms: dict[str, ArmRun],
    ids: np.ndarray,
    params: np.ndarray,
    *,
    k: int,
    order_seed: int,
    sampling_seed: int = 0,
) -> pd.DataFrame:
    """Every (arm, model seed) run on every instance, instance after instance; within an instance the runs go in
    a seeded random order (numpy default_rng(order_seed), one permutation per instance), so that drift in the
    machine's load cannot favour an arm.

    Args:
        ids: the instances' problem_ids [N]; params: their physical parameters [N, P].
    Returns:
        one row per solve: problem_id, arm, model_seed, run_order, candidate, t_end_s (from the instance's
        arrival), sample_s, ready_s (candidates drawn / refined), solver, status, success, fallback, iterations,
        violation, feasible (success and V < FEASIBLE_TOL), objective (t_f; NaN unless feasible).
    """
    import torch  # here: the report stage imports this module for Table 3's statistics, and needs no torch

    runs = [(name, seed) for name, arm in arms.items() for seed in arm.sources]
    rng, rows, order = np.random.default_rng(order_seed), [], 0
    for pid, p in zip(ids, params):
        for j in rng.permutation(len(runs)):
            name, seed = runs[j]
            arm = arms[name]
            run = run_instance(problem, p, arm.sources[seed], k=k, seed=draw_seed(sampling_seed, seed, pid),
                               sampling=arm.sampling, projection=arm.projection, pool=pool, spec=arm.spec,
                               rank=arm.rank)  # fmt: skip
            found, sample_s, ready_s = run.found, run.sample_s, run.ready_s
            x = np.stack([r.x for _, _, r in found])
            with torch.no_grad():
                v = problem.violation(torch.as_tensor(np.nan_to_num(x)), torch.as_tensor(np.repeat(p[None], len(x), 0)))
            for (when, i, r), vi in zip(found, v.numpy()):
                ok = bool(r.success and np.isfinite(r.x).all() and vi < FEASIBLE_TOL)
                rows.append(
                    dict(
                        problem_id=int(pid), arm=name, model_seed=int(seed), run_order=order, candidate=int(i),
                        t_end_s=when, sample_s=sample_s, ready_s=ready_s, solver=arms[name].setting,
                        status=r.status, success=bool(r.success), fallback=bool(r.fallback),
                        iterations=int(r.iterations), violation=float(vi), feasible=ok,
                        objective=float(r.x[0]) if ok else np.nan,
                    )
                )  # fmt: skip
            order += 1
    return pd.DataFrame(rows)


def with_gaps(events: pd.DataFrame, reference: pd.Series) -> pd.DataFrame:
    """events with best_known (min of the data generator's best, `reference` by problem_id, and every feasible
    solve of the table) and gap = (objective - best_known) / |best_known| (inf for an infeasible solve)."""
    table_best = events.groupby("problem_id").objective.transform("min").to_numpy(float)
    best = np.fmin(events.problem_id.map(reference).to_numpy(float), table_best)
    gap = (events.objective.to_numpy(float) - best) / np.abs(best)
    return events.assign(best_known=best, gap=np.where(events.feasible.to_numpy(bool), gap, np.inf))


def run_metrics(t_end_s: np.ndarray, gap: np.ndarray, *, budgets=BUDGETS_S, within: float = WITHIN) -> dict:
    """One run's timing statistics from its solves' end times [k] and gaps [k] (inf: infeasible).

    Returns:
        t_first_feasible_s, t_within_1pct_s (the first end time with gap <= within) and gap_at_<ms>ms per budget
        (the best gap among the solves ended by then); inf where there is none.
    """
    order = np.argsort(t_end_s, kind="stable")
    t, g = np.asarray(t_end_s, float)[order], np.asarray(gap, float)[order]
    g = np.where(np.isfinite(g), g, np.inf)
    first = lambda mask: float(t[mask][0]) if mask.any() else np.inf  # noqa: E731
    out = {"t_first_feasible_s": first(np.isfinite(g)), "t_within_1pct_s": first(g <= within)}
    for b in budgets:
        done = g[t <= b]
        out[f"gap_at_{round(b * 1000)}ms"] = float(done.min()) if len(done) else np.inf
    return out


def per_run(events: pd.DataFrame) -> pd.DataFrame:
    """run_metrics of every (problem_id, arm, model_seed) run of with_gaps(events)."""
    rows = [
        {"problem_id": pid, "arm": arm, "model_seed": seed, **run_metrics(g.t_end_s.to_numpy(), g.gap.to_numpy())}
        for (pid, arm, seed), g in events.groupby(["problem_id", "arm", "model_seed"], sort=True)
    ]
    return pd.DataFrame(rows)


def anytime(events: pd.DataFrame, grid: np.ndarray) -> dict[str, np.ndarray]:
    """Each arm's best-so-far gap on a wall-time grid [T], per (seed, instance): arm -> [S, N, T] (inf before its
    first feasible solve), seeds and instances in ascending order."""
    ids = np.sort(events.problem_id.unique())
    out = {}
    for arm, g in events.groupby("arm"):
        seeds = np.sort(g.model_seed.unique())
        m = np.full((len(seeds), len(ids), len(grid)), np.inf)
        for (seed, pid), r in g.groupby(["model_seed", "problem_id"]):
            t, gap = r.t_end_s.to_numpy(), r.gap.to_numpy()
            done = t[:, None] <= grid[None, :]
            m[np.searchsorted(seeds, seed), np.searchsorted(ids, pid)] = np.where(done, gap[:, None], np.inf).min(0)
        out[arm] = m
    return out


def _matrix(runs: pd.DataFrame, arm: str, col: str, ids: np.ndarray) -> np.ndarray:
    """One arm's per-run values as [S, N, 1] (seeds ascending, instances `ids`; NaN where a run is missing)."""
    g = runs[runs.arm == arm].pivot(index="model_seed", columns="problem_id", values=col)
    return g.reindex(columns=ids).to_numpy(float)[:, :, None]


def boot_medians(m: np.ndarray, idx_s: np.ndarray, idx_p: np.ndarray, chunk: int = 100) -> np.ndarray:
    """Two-level bootstrap medians: replicate b pools seeds idx_s[b] [S] at instances idx_p[b] [N] of m [S, N, T].

    Returns:
        [B, T] medians of the pools (inf counts as a value: never reached).
    """
    out = []
    for i in range(0, len(idx_p), chunk):
        s, p = idx_s[i : i + chunk], idx_p[i : i + chunk]
        pool = m[s[:, :, None], p[:, None, :]]  # [b, S, N, T]
        out.append(np.median(pool.reshape(len(s), -1, m.shape[2]), axis=1))
    return np.concatenate(out)


def _draws(rng, b: int, n: int) -> np.ndarray:
    return rng.integers(0, n, size=(b, n))


def summarise(events: pd.DataFrame, *, n_boot: int = 2000, seed: int = 0, n_grid: int = 48) -> tuple[dict, dict]:
    """Table 3 of one problem from with_gaps(events): medians, the best arms, their ratio, the anytime curves.

    Per arm the medians over instances, pooled over model seeds, of METRICS; best_learned / best_baseline: the
    arms (with and without a model) of least median t_within_1pct_s; ratio_within_1pct: best_learned's median over
    best_baseline's, with a two-level paired bootstrap (each arm's seeds drawn with replacement, then the same
    instances for both) 95 % percentile interval.

    Returns:
        (the headline: {arm: {metric: median or None for inf}, best_learned, best_baseline, ratio_within_1pct:
        {estimate, lo, hi}}, the curves: {"t_s": grid [T], arm: {"median", "lo", "hi"} each [T]}).
    """
    runs, ids = per_run(events), np.sort(events.problem_id.unique())
    arms = ordered(runs.arm.unique())
    head = {a: {m: json_float(np.median(runs[runs.arm == a][m])) for m in METRICS} for a in arms}
    med = {a: float(np.median(runs[runs.arm == a].t_within_1pct_s)) for a in arms}
    learned = [a for a in arms if get_arm(root(a)).trained]
    base = [a for a in arms if not get_arm(root(a)).trained]
    pick = lambda group: min(group, key=lambda a: (med[a], arms.index(a))) if group else None  # noqa: E731
    head["best_learned"], head["best_baseline"] = pick(learned), pick(base)
    rng = np.random.default_rng(seed)
    idx_p = _draws(rng, n_boot, len(ids))
    ratio = {"estimate": None, "lo": None, "hi": None}
    if learned and base:
        a, b = (_matrix(runs, x, "t_within_1pct_s", ids) for x in (head["best_learned"], head["best_baseline"]))
        ma = boot_medians(a, _draws(rng, n_boot, len(a)), idx_p)[:, 0]
        mb = boot_medians(b, _draws(rng, n_boot, len(b)), idx_p)[:, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = ma / mb
        r = r[~np.isnan(r)]
        est = med[head["best_learned"]] / med[head["best_baseline"]] if med[head["best_baseline"]] else np.inf
        lo, hi = np.quantile(r, [0.025, 0.975], method="inverted_cdf") if len(r) else (np.nan, np.nan)
        ratio = {"estimate": json_float(est), "lo": json_float(lo), "hi": json_float(hi)}
    head["ratio_within_1pct"] = ratio
    t_max = max(float(events.t_end_s.max()), 2e-3)
    grid = np.geomspace(1e-3, t_max, n_grid)
    curves = {"t_s": grid}
    for arm, m in anytime(events, grid).items():
        boot = boot_medians(m, _draws(rng, n_boot, len(m)), idx_p)
        lo, hi = np.quantile(boot, [0.025, 0.975], axis=0, method="inverted_cdf")
        curves[arm] = {"median": np.median(m.reshape(-1, len(grid)), axis=0), "lo": lo, "hi": hi}
    return head, curves


def plot_curves(curves: dict, path: Path, *, title: str = "", cap: float = 1.0) -> Path:
    """PNG: each arm's median best-so-far gap against wall time (log-log), its 95 % interval shaded; gaps above
    `cap` (none feasible yet: inf) are drawn at the cap."""
    from trajdiff.arms import color
    from trajdiff.infra.io import new_figure, save_figure

    fig = new_figure(figsize=(6, 4))
    ax = fig.add_subplot()
    t_ms = curves["t_s"] * 1000
    floor = 1e-5
    for arm in ordered([a for a in curves if a != "t_s"]):
        c = curves[arm]
        y = [np.clip(np.nan_to_num(c[k], posinf=cap), floor, cap) for k in ("median", "lo", "hi")]
        (line,) = ax.plot(t_ms, y[0], label=label(arm), color=color(arm))
        ax.fill_between(t_ms, y[1], y[2], color=line.get_color(), alpha=0.15, linewidth=0)
    for b in BUDGETS_S:
        ax.axvline(b * 1000, color="0.7", linestyle=":", linewidth=1)
    ax.axhline(WITHIN, color="0.7", linestyle="--", linewidth=1)
    ax.set(
        xscale="log", yscale="log", xlabel="wall time since the instance arrived (ms)", ylim=(floor * 0.8, cap * 1.2)
    )
    ax.set_ylabel(f"median gap to the best known (top: none, or >= {cap:g})")
    ax.set_title(title)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


__all__ = [
    "ArmRun",
    "per_run",
    "plot_curves",
    "prepare_arms",
    "run_metrics",
    "run_table",
    "summarise",
    "with_gaps",
]
