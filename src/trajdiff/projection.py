"""Sampling-time constraint handling: terminal projection of samples onto V = 0 by a batched optimiser."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .problems import FEASIBLE_TOL, Normaliser, Problem


@dataclass(frozen=True)
class ProjectionResult:
    """Projected samples and what the projection did, per sample.

    Attributes:
        x: projected samples, physical units [M, D].
        violation: V after the projection [M].
        steps_taken: optimiser steps each sample took before it stopped (feasible or out of steps) [M].
        wall_s: wall time of the whole projection.
    """

    x: np.ndarray
    violation: np.ndarray
    steps_taken: np.ndarray
    wall_s: float


def project(
    problem: Problem,
    norm: Normaliser,
    x: np.ndarray,
    p: np.ndarray,
    *,
    steps: int = 100,
    lr: float = 0.01,
    stop_below: float = 0.1 * FEASIBLE_TOL,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    batch_size: int = 8192,
) -> ProjectionResult:
    """Minimise V in the model's normalised box with Adam, every sample on its own, all of them at once.

    Each sample z = x_to_unit(x) takes up to `steps` Adam steps (Kingma & Ba, 2015, Alg. 1) on V(x_from_unit(z), p),
    is clipped to the normalised box (Normaliser.unit_bounds; [-1, 1] for the box normaliser) after each step,
    and stops (keeps its z, its moments freeze) once V < stop_below, so a feasible sample is not moved further
    than it needs to be. Samples already below stop_below are returned unchanged; steps=0 returns x bit for bit.

    Args:
        x: samples, physical [M, D]; p: their problems' parameters [M, P]; steps: Adam steps at most;
        lr: Adam step size in the normalised box; stop_below: the V at which a sample stops;
        batch_size: samples optimised together (memory).
    Returns:
        ProjectionResult (x in physical units, float64).
    """
    if steps < 0 or lr <= 0 or not np.isfinite(lr):
        raise ValueError(f"steps must be >= 0 and lr a positive number, got steps={steps}, lr={lr}")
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
            betas=betas,
            eps=eps,
        )
        out.append(xb), viol.append(vb), taken.append(kb)
    cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape)  # noqa: E731
    return ProjectionResult(
        cat(out, (0, problem.x_dim)), cat(viol, (0,)), cat(taken, (0,)).astype(np.int64), time.perf_counter() - t0
    )


def _project_batch(problem, norm, x, p, *, steps, lr, stop_below, betas, eps):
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
    z_lo, z_hi = norm.unit_bounds(x)
    z = torch.clamp(norm.x_to_unit(x), z_lo, z_hi)
    taken = torch.zeros(len(z), dtype=torch.int64)
    rows = torch.arange(len(z))  # the active rows of z, and their state below
    za, pa = z.clone(), p
    m, s = torch.zeros_like(z), torch.zeros_like(z)
    b1, b2 = betas
    for k in range(1, steps + 1):
        za.requires_grad_(True)
        v = problem.violation(norm.x_from_unit(za), pa)
        (g,) = torch.autograd.grad(v.sum(), za)
        za = za.detach()
        keep = v.detach() >= stop_below
        if not keep.all():  # these rows stop here: write them back and drop them
            z[rows[~keep]] = za[~keep]
            rows, za, pa, g, m, s = rows[keep], za[keep], pa[keep], g[keep], m[keep], s[keep]
            if len(rows) == 0:
                break
        m = b1 * m + (1 - b1) * g  # Adam's first and second moments (Kingma & Ba, 2015, Alg. 1)
        s = b2 * s + (1 - b2) * g * g
        taken[rows] = k
        kk = torch.full((len(rows), 1), k, dtype=torch.float64)
        step = lr * (m / (1 - b1**kk)) / ((s / (1 - b2**kk)).sqrt() + eps)  # bias-corrected step
        za = torch.clamp(za - step, z_lo, z_hi)
    z[rows] = za
    x_out = norm.x_from_unit(z)
    # Samples that never moved keep their exact input (clamping and the affine round trip are not exact).
    x_out = torch.where((taken == 0)[:, None], x, x_out)
    with torch.no_grad():
        v = problem.violation(x_out, p)
    return x_out.numpy(), v.numpy(), taken.numpy()
