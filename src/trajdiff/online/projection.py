"""Sampling-time constraint handling: terminal projection of samples onto V = 0 by a batched optimiser."""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pyarrow as pa
import torch

from trajdiff.infra.config import PROJECTION_PRECISIONS, keyword_group, no_other_keywords
from trajdiff.modeling.sampler import samples_table
from trajdiff.problems import FEASIBLE_TOL, Normaliser, Problem

PRECISIONS = dict(zip(PROJECTION_PRECISIONS, (torch.float64, torch.float32)))  # config name -> torch dtype
ENGINES = ("torch", "casadi")  # project()'s: torch batches (any precision), CasADi rows (fp64, small batches)
CASADI_CHUNK = 20  # Adam steps per CasADi call; the loop stops after the chunk in which the last row stopped


@dataclass(frozen=True)
class ProjectionResult:
    """Projected samples and what the projection did, per sample.

    Attributes:
        x: projected samples, physical units [M, D].
        violation: V after the projection [M].
        steps_taken: optimiser steps each sample took before it stopped (feasible, stalled or out of steps) [M].
        wall_s: wall time of the whole projection.
    """

    x: np.ndarray
    violation: np.ndarray
    steps_taken: np.ndarray
    wall_s: float


@dataclass(frozen=True)
class AdamConstants:
    """Adam's constants of the projection (Kingma & Ba, 2015): the moments' decay rates and the denominator's eps."""

    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8


@dataclass(frozen=True)
class StallStop:
    """The projection's stall stop: every `window` steps (0: never) a sample whose V is above `ratio` times its V
    `window` steps before stops where it is. project() also takes its fields as stall_window and stall_ratio."""

    window: int = 0
    ratio: float = 0.5


STALL_KEYWORDS = {"stall_window": "window", "stall_ratio": "ratio"}


def project(
    problem: Problem,
    norm: Normaliser,
    x: np.ndarray,
    p: np.ndarray,
    *,
    steps: int = 100,
    lr: float = 0.01,
    stop_below: float = 0.1 * FEASIBLE_TOL,
    batch_size: int = 8192,
    precision: str = "fp64",
    engine: str = "torch",
    stall: StallStop | None = None,
    adam: AdamConstants | None = None,
    **keywords,
) -> ProjectionResult:
    """Minimise V in the model's normalised box with Adam, every sample on its own, all of them at once.

    Each sample z = x_to_unit(x) takes up to `steps` Adam steps (Kingma & Ba, 2015, Alg. 1) on V(x_from_unit(z), p),
    is clipped to the normalised box (Normaliser.unit_bounds; [-1, 1] for the box normaliser) after each step,
    and stops (keeps its z, its moments freeze) once V < stop_below, so a feasible sample is not moved further
    than it needs to be. Samples already below stop_below are returned unchanged; steps=0 returns x bit for bit.
    With stall_window = W > 0 a sample also stops when it stalls: at steps W, 2W, ..., if its V is above
    stall_ratio times its V W steps before (a sample stuck in a local minimum of V would take every step left).

    Args:
        x: samples, physical [M, D]; p: their problems' parameters [M, P]; steps: Adam steps at most;
        lr: Adam step size in the normalised box; stop_below: the V at which a sample stops;
        batch_size: samples optimised together (memory); precision: "fp64" or "fp32", the arithmetic of the
        optimisation (the returned x and V are float64: V is evaluated again in float64 on the result);
        stall: StallStop, or its fields as the keywords stall_window (W, 0 = never stop a sample before `steps`
        unless it is feasible) and stall_ratio (in (0, 1]).
        engine: "torch" (batches of batch_size rows) or "casadi" (precision fp64 only: the same Adam path row by
        row through the problem's CasADi V, equal to torch's fp64 to about 1e-11 and several times faster at the
        few rows of one instance, where torch's per-operation cost dominates; batch_size is not used).
        adam: AdamConstants, or its fields as keywords (betas, eps).
    Returns:
        ProjectionResult (x in physical units, float64).
    """
    stall = keyword_group(StallStop, stall, keywords, rename=STALL_KEYWORDS)
    adam = keyword_group(AdamConstants, adam, keywords)
    no_other_keywords(keywords, "project")
    _check_options(steps, lr, precision, stall.window, stall.ratio)
    if engine not in ENGINES or (engine == "casadi" and precision != "fp64"):
        raise ValueError(f"engine must be one of {list(ENGINES)} (casadi: fp64 only), got {engine!r}, {precision!r}")
    t0 = time.perf_counter()
    opts = dict(steps=steps, lr=lr, stop_below=stop_below, stall_window=stall.window, stall_ratio=stall.ratio)
    if engine == "casadi" and steps > 0 and len(x):
        xb, vb, kb = _project_casadi(problem, norm, np.asarray(x, float), np.asarray(p, float), adam, **opts)
        return ProjectionResult(xb, vb, kb, time.perf_counter() - t0)
    xb, vb, kb = _project_torch(problem, norm, x, p, batch_size, adam, dtype=PRECISIONS[precision], **opts)
    return ProjectionResult(xb, vb, kb, time.perf_counter() - t0)


def _project_torch(problem, norm, x, p, batch_size, adam, **opts):
    """project() with engine "torch": _project_batch on each batch of batch_size rows, (x [M, D], V [M], steps [M])."""
    out, viol, taken = [], [], []
    for i in range(0, len(x), batch_size):
        xb, vb, kb = _project_batch(
            problem,
            norm,
            torch.as_tensor(x[i : i + batch_size], dtype=torch.float64),
            torch.as_tensor(p[i : i + batch_size], dtype=torch.float64),
            betas=adam.betas,
            eps=adam.eps,
            **opts,
        )
        out.append(xb), viol.append(vb), taken.append(kb)
    cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape)  # noqa: E731
    return cat(out, (0, problem.x_dim)), cat(viol, (0,)), cat(taken, (0,)).astype(np.int64)


def _check_options(steps, lr, precision, stall_window, stall_ratio) -> None:
    if steps < 0 or lr <= 0 or not np.isfinite(lr):
        raise ValueError(f"steps must be >= 0 and lr a positive number, got steps={steps}, lr={lr}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if stall_window < 0 or not 0 < stall_ratio <= 1:
        raise ValueError(f"stall_window must be >= 0 and stall_ratio in (0, 1], got {stall_window}, {stall_ratio}")


def _project_batch(problem, norm, x, p, *, steps, lr, stop_below, betas, eps, dtype, stall_window, stall_ratio):
    """One batch of project(): numpy (x [B, D], V [B], steps taken [B]).

    Only the samples still above stop_below are evaluated: a stopped sample never moves again (its z and V are
    fixed), so the active rows are compacted out of the batch as they stop, and every active row has taken the same
    number of steps k. Each row follows the same Adam path as in a full-batch loop; the vectorised kernels may round
    a row differently at another batch size (measured: x within 1e-13, the same steps taken).
    """
    if steps == 0:
        with torch.no_grad():
            v = problem.violation(x, p)
        return x.numpy(), v.numpy(), np.zeros(len(x), np.int64)
    x_in, p_in, x, p = x, p, x.to(dtype), p.to(dtype)
    z_lo, z_hi = norm.unit_bounds(x)
    z = torch.clamp(norm.x_to_unit(x), z_lo, z_hi)
    taken = torch.zeros(len(z), dtype=torch.int64)
    rows = torch.arange(len(z))  # the active rows of z, and their state below
    za, pa = z.clone(), p
    m, s = torch.zeros_like(z), torch.zeros_like(z)
    v_then = None  # V of the active rows stall_window steps ago
    b1, b2 = betas
    for k in range(1, steps + 1):
        za.requires_grad_(True)
        v = problem.violation(norm.x_from_unit(za), pa)
        (g,) = torch.autograd.grad(v.sum(), za)
        za, v = za.detach(), v.detach()
        keep = v >= stop_below
        if stall_window and (k - 1) % stall_window == 0:  # V before step k: W, 2W, ... steps taken
            if v_then is not None:
                keep &= v <= stall_ratio * v_then  # a stalled row stops where it is
            v_then = v
        if not keep.all():  # these rows stop here: write them back and drop them
            z[rows[~keep]] = za[~keep]
            rows, za, pa, g, m, s = rows[keep], za[keep], pa[keep], g[keep], m[keep], s[keep]
            if v_then is not None:
                v_then = v_then[keep]
            if len(rows) == 0:
                break
        m = b1 * m + (1 - b1) * g  # Adam's first and second moments (Kingma & Ba, 2015, Alg. 1)
        s = b2 * s + (1 - b2) * g * g
        taken[rows] = k
        step = lr * (m / (1 - b1**k)) / ((s / (1 - b2**k)).sqrt() + eps)  # bias-corrected step (k: every row's)
        za = torch.clamp(za - step, z_lo, z_hi)
    z[rows] = za
    x_out = norm.x_from_unit(z.double())
    # Samples that never moved keep their exact input (clamping and the affine round trip are not exact).
    x_out = torch.where((taken == 0)[:, None], x_in, x_out)
    with torch.no_grad():
        v = problem.violation(x_out, p_in)
    return x_out.numpy(), v.numpy(), taken.numpy()


def _project_casadi(problem, norm, x, p, adam, *, steps, **opts):
    """project() with engine "casadi": (x [M, D], V [M], steps taken [M]), numpy float64.

    Every row runs the Adam path of _project_batch in float64, CASADI_CHUNK steps per call of
    _adam_chunk(...).map(M); a stopped row's state is frozen inside the step (if_else), so the rows need no
    compaction, and the loop ends after the chunk in which the last row stopped (or took its `steps`).
    """
    bounds = tuple(b.tobytes() for b in (norm.x_lo, norm.x_hi, norm.box_lo, norm.box_hi))
    chunk, violation = _adam_chunk(problem, *bounds, adam, **opts)
    chunk = chunk.map(len(x))
    z_lo, z_hi = norm.unit_bounds()
    rows = np.ones((1, len(x)))
    state = [np.clip(norm.x_to_unit(x), z_lo, z_hi).T, np.zeros(x.shape[::-1]), np.zeros(x.shape[::-1])]
    state += [0 * rows, rows, 0 * rows, steps * rows, p.T]  # k, alive, v_then, the step budget, p
    for _ in range(0, steps, CASADI_CHUNK):
        state = [np.asarray(o)[:, CASADI_CHUNK - 1 :: CASADI_CHUNK] for o in chunk(*state)]  # after the last step
        if not state[4].any():
            break
    taken = state[3].ravel().astype(np.int64)
    x_out = norm.x_from_unit(state[0].T)
    x_out[taken == 0] = x[taken == 0]  # samples that never moved keep their exact input, as in _project_batch
    v = np.asarray(violation.map(len(x))(x_out.T, p.T)[0]).ravel()
    return x_out, v, taken


@functools.lru_cache(maxsize=16)
def _adam_chunk(problem, x_lo, x_hi, box_lo, box_hi, adam, *, lr, stop_below, stall_window, stall_ratio):
    """CASADI_CHUNK Adam steps of one row of _project_batch as a CasADi Function (mapaccum of one step), and the
    problem's CasADi V (built once: building either costs about 0.1 s).

    The normaliser comes as the bytes of its float64 arrays (hashable, for the cache). The state is (z [D],
    m [D], s [D], k: steps the row took, alive: 1 until it stops, v_then: its V at its last stall check, k_max: its
    step budget, p [P]); a row stops, as in _project_batch, once V < stop_below, when it stalls, or at k_max steps.
    """
    lo, hi, blo, bhi = (np.frombuffer(b) for b in (x_lo, x_hi, box_lo, box_hi))
    norm = Normaliser(x_lo=lo, x_hi=hi, y_lo=np.zeros(0), y_hi=np.zeros(0), box_lo=blo, box_hi=bhi)  # x's maps only
    z_lo, z_hi = norm.unit_bounds()
    D, P = problem.x_dim, problem.param_dim
    z, m, s, p = ca.SX.sym("z", D), ca.SX.sym("m", D), ca.SX.sym("s", D), ca.SX.sym("p", P)
    k, alive, v_then, k_max = ca.SX.sym("k"), ca.SX.sym("alive"), ca.SX.sym("v_then"), ca.SX.sym("k_max")
    violation = problem.casadi_violation()
    v = violation(norm.x_from_unit(z), p)[0]
    g = ca.gradient(v, z)
    go = ca.logic_and(ca.logic_and(alive, k < k_max), v >= stop_below)
    v_next = v_then
    if stall_window:  # every W steps the row's V against its V W steps before (none at k = 0)
        check = ca.fmod(k, stall_window) == 0
        go = ca.logic_and(go, ca.logic_or(ca.logic_not(ca.logic_and(check, k > 0)), v <= stall_ratio * v_then))
        v_next = ca.if_else(check, v, v_then)
    (b1, b2), k1 = adam.betas, k + 1
    m1 = b1 * m + (1 - b1) * g  # Adam's first and second moments (Kingma & Ba, 2015, Alg. 1)
    s1 = b2 * s + (1 - b2) * g * g
    step = lr * (m1 / (1 - b1**k1)) / (ca.sqrt(s1 / (1 - b2**k1)) + adam.eps)  # bias-corrected step
    z1 = ca.fmin(ca.fmax(z - step, ca.DM(z_lo)), ca.DM(z_hi))
    frozen = [ca.if_else(go, new, old) for new, old in ((z1, z), (m1, m), (s1, s))]
    f = ca.Function("adam_step", [z, m, s, k, alive, v_then, k_max, p], [*frozen, k + go, go, v_next, k_max, p])
    return f.mapaccum("adam_chunk", CASADI_CHUNK, range(8), range(8)), violation


def project_table(
    problem: Problem,
    norm: Normaliser,
    raw: pa.Table,
    p_by_id: dict,
    raw_timing: dict,
    *,
    arm: str,
    **options,
) -> tuple[pa.Table, dict]:
    """The sampling-time arm `arm` (<base>_proj): every sample of a samples table projected (project()).

    Args:
        raw: the base arm's samples table (sampler.samples_table; one block of rows per model seed).
        p_by_id: problem_id -> physical parameters [P].
        raw_timing: the base arm's sample metrics (sample_time_per_sample_s, and extra_time_per_sample_s when the
            base arm is itself sampling-time, e.g. a guided arm).
        options: project()'s keyword arguments (steps, lr, batch_size, precision, stall_window, stall_ratio).
    Returns:
        The projected samples table (plus raw_violation and projection_steps columns), and its metrics: what a
        candidate costs (sampling + projection), the extra cost against the unguided sampling, feasible ratios
        before and after, and how far the samples moved (t_f, controls in the normalised box).
    """
    df = raw.select(["problem_id", "model_seed", "sample_idx", "x", "violation"]).to_pandas()
    x0, p = np.stack(df.x.to_numpy()), np.stack([p_by_id[i] for i in df.problem_id])
    res = project(problem, norm, x0, p, **options)
    table = _projected_samples(problem, df, res, p, arm)
    table = table.append_column("raw_violation", pa.array(df.violation.to_numpy()))
    table = table.append_column("projection_steps", pa.array(res.steps_taken))
    metrics = _cost_metrics(raw_timing, res.wall_s / max(len(x0), 1))
    dz = norm.x_to_unit(res.x) - norm.x_to_unit(x0)
    metrics |= {
        "n": int(len(x0)),
        "feasible_permille_raw": float((df.violation.to_numpy() < FEASIBLE_TOL).mean() * 1000),
        "feasible_permille": float((res.violation < FEASIBLE_TOL).mean() * 1000),
        "violation_mean": float(res.violation.mean()),
        "tf_rel_change_mean": float(np.mean(np.abs(res.x[:, 0] - x0[:, 0]) / x0[:, 0])),
        "control_rms_change": float(np.sqrt(np.mean(dz[:, 1:] ** 2))),
        "steps_taken_mean": float(res.steps_taken.mean()),
    }
    return table, metrics


def _projected_samples(problem: Problem, df, res: ProjectionResult, p: np.ndarray, arm: str) -> pa.Table:
    """The projected samples as the arm's samples table, one block per model seed in the raw table's order."""
    blocks = []
    for seed, idx in df.groupby("model_seed", sort=False).indices.items():  # uniform: one block per seed
        rows = df.iloc[idx]
        n_samples = int(rows.sample_idx.max()) + 1
        blocks.append(
            samples_table(
                problem,
                res.x[idx],
                p[idx][::n_samples],
                rows.problem_id.to_numpy()[::n_samples],
                n_samples=n_samples,
                method=arm,
                model_seed=int(seed),
            )
        )
    return pa.concat_tables(blocks)


def _cost_metrics(raw_timing: dict, per_sample: float) -> dict:
    """What a candidate of the arm costs: the base arm's sampling time plus `per_sample`, the projection's."""
    raw_time = raw_timing["sample_time_per_sample_s"]
    # A base arm that is itself sampling-time (a guided arm) brings its own extra time on top of the unguided
    # sampling: the extra cost of this arm is both methods', against the unguided sampling time per sample.
    base_extra = raw_timing.get("extra_time_per_sample_s") or 0.0
    extra, plain_time = base_extra + per_sample, raw_time - base_extra
    return {
        "sample_time_per_sample_s": raw_time + per_sample,  # what a user pays per candidate: sampling + S
        "projection_time_per_sample_s": per_sample,
        "projection_cost_ratio": per_sample / raw_time if raw_time > 0 else None,
        "extra_time_per_sample_s": extra,  # the names every sampling-time arm shares (the report's)
        "extra_cost_ratio": extra / plain_time if plain_time > 0 else None,
    }
