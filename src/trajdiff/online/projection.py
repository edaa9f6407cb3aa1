"""Sampling-time constraint handling: terminal projection of samples onto V = 0 by a batched optimiser."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch

from trajdiff.infra.config import PROJECTION_PRECISIONS, keyword_group, no_other_keywords
from trajdiff.modeling.sampler import samples_table
from trajdiff.problems import FEASIBLE_TOL, Normaliser, Problem

PRECISIONS = dict(zip(PROJECTION_PRECISIONS, (torch.float64, torch.float32)))  # config name -> torch dtype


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
    stall_window: int = 0,
    stall_ratio: float = 0.5,
    adam: AdamConstants | None = None,
    **adam_keywords,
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
        stall_window: W, 0 = never stop a sample before `steps` unless it is feasible; stall_ratio: in (0, 1].
        adam: AdamConstants, or its fields as keywords (betas, eps).
    Returns:
        ProjectionResult (x in physical units, float64).
    """
    adam = keyword_group(AdamConstants, adam, adam_keywords)
    no_other_keywords(adam_keywords, "project")
    _check_options(steps, lr, precision, stall_window, stall_ratio)
    t0 = time.perf_counter()
    out, viol, taken = [], [], []
    for i in range(0, len(x), batch_size):
        xb, vb, kb = _project_batch(
            problem,
            norm,
            torch.as_tensor(x[i : i + batch_size], dtype=torch.float64),
            torch.as_tensor(p[i : i + batch_size], dtype=torch.float64),
            steps=steps,
            lr=lr,
            stop_below=stop_below,
            betas=adam.betas,
            eps=adam.eps,
            dtype=PRECISIONS[precision],
            stall_window=stall_window,
            stall_ratio=stall_ratio,
        )
        out.append(xb), viol.append(vb), taken.append(kb)
    cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape)  # noqa: E731
    return ProjectionResult(
        cat(out, (0, problem.x_dim)), cat(viol, (0,)), cat(taken, (0,)).astype(np.int64), time.perf_counter() - t0
    )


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
