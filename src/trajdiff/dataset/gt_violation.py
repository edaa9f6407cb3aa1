"""Ground-truth violation curves: V of training solutions forward-noised to every diffusion step."""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.problems import Normaliser, Problem


def violation_curve(
    problem: Problem,
    norm: Normaliser,
    schedule: DDPMSchedule,
    x0: np.ndarray,
    p: np.ndarray,
    *,
    n_draws: int,
    generator: torch.Generator,
    steps_per_chunk: int = 10,
    progress: bool = True,
) -> pd.DataFrame:
    """mu_GT[t] = E_eps V(clip(q_sample(x0, t)), y) for t = 0..K-1 (the paper's Eq. for mu_vio_GT).

    clip: to the normaliser's box in normalised space (Normaliser.unit_bounds; [-1, 1] for the box normaliser).

    Args:
        x0: [M, D] physical training solutions; p: [M, P] their instance parameters.
        n_draws: noise draws per point and step (paper: 100, with M = 128).
    Returns:
        One row per step t: mean, sd, 95 % CI of the mean, the 2.5/25/50/97.5 % quantiles
        of V over all M * n_draws evaluations, and the mean of every violation term.
    """
    z0 = torch.as_tensor(norm.x_to_unit(x0), dtype=torch.float32)
    pt = torch.as_tensor(p, dtype=torch.float32)
    z_lo, z_hi = norm.unit_bounds(z0)
    M, D, K = z0.shape[0], z0.shape[1], schedule.n_steps
    rows = []
    chunks = range(0, K, steps_per_chunk)
    for t0 in tqdm(chunks, desc=f"gt_violation {problem.name}", disable=not progress, mininterval=1.0):
        ts = torch.arange(t0, min(t0 + steps_per_chunk, K))
        T = len(ts)
        # Every (step, point, draw) triple in one batch: [T * M * n_draws, D].
        x = z0.expand(T, n_draws, M, D).reshape(-1, D)
        t = ts.repeat_interleave(n_draws * M)
        noise = torch.randn(x.shape, generator=generator)
        xt = torch.clamp(schedule.q_sample(x, t, noise), z_lo, z_hi)
        phys = norm.x_from_unit(xt.double())
        with torch.no_grad():
            terms = problem.violation_terms(phys, pt.double().repeat(T * n_draws, 1))
        V = sum(terms.values()).view(T, -1)
        q = torch.quantile(V, torch.tensor([0.025, 0.25, 0.5, 0.975], dtype=V.dtype), dim=1)
        mean, sd = V.mean(1), V.std(1)
        half = 1.96 * sd / np.sqrt(V.shape[1])
        for i in range(T):
            row = {
                "t": int(ts[i]),
                "mean": float(mean[i]),
                "sd": float(sd[i]),
                "ci_lo": float(mean[i] - half[i]),
                "ci_hi": float(mean[i] + half[i]),
                "q025": float(q[0, i]),
                "q25": float(q[1, i]),
                "median": float(q[2, i]),
                "q975": float(q[3, i]),
            }
            row.update({f"mean_{k}": float(v.view(T, -1)[i].mean()) for k, v in terms.items()})
            rows.append(row)
    return pd.DataFrame(rows)


def pick_points(n_total: int, n_points: int, generator: torch.Generator) -> np.ndarray:
    """n_points distinct row indices (all rows when fewer exist), sorted."""
    n = min(n_points, n_total)
    return np.sort(torch.randperm(n_total, generator=generator)[:n].numpy())


def plot_curve(ax, curve: pd.DataFrame, *, title: str = "") -> None:
    """The paper's Fig. 4: mean V per step with its 95 % band (log scale)."""
    ax.fill_between(
        curve.t, curve.q025.clip(lower=1e-6), curve.q975.clip(lower=1e-6), alpha=0.25, label="2.5-97.5 % of V"
    )
    ax.fill_between(
        curve.t, curve.ci_lo.clip(lower=1e-6), curve.ci_hi.clip(lower=1e-6), alpha=0.5, label="95 % CI of mean"
    )
    ax.plot(curve.t, curve["mean"].clip(lower=1e-6), lw=1.5, label="mean V")
    ax.set_yscale("log")
    ax.set_xlabel("diffusion step k")
    ax.set_ylabel("ground-truth violation V")
    ax.set_title(title)
    ax.legend(fontsize=7)


CORRUPTION_STEPS = (0, 10, 50, 100, 200, 350, 499)  # the steps drawn for a 500-step schedule


def plot_corruption(
    fig,
    problem: Problem,
    norm: Normaliser,
    schedule: DDPMSchedule,
    x0: np.ndarray,
    p: np.ndarray,
    *,
    steps=None,
    generator: torch.Generator,
) -> None:
    """The paper's Figs. 5-6: one training trajectory at increasing noise, with its V.

    steps: the noise steps k drawn; None: CORRUPTION_STEPS of a 500-step schedule, scaled to this schedule's.
    """
    if steps is None:
        last = schedule.n_steps - 1
        steps = tuple(dict.fromkeys(round(k * last / 499) for k in CORRUPTION_STEPS))
    z0 = torch.as_tensor(norm.x_to_unit(x0[None]), dtype=torch.float32).expand(len(steps), -1)
    t = torch.as_tensor(steps)
    z_lo, z_hi = norm.unit_bounds(z0)
    xt = torch.clamp(schedule.q_sample(z0, t, torch.randn(z0.shape, generator=generator)), z_lo, z_hi)
    phys = norm.x_from_unit(xt.double())
    V = problem.violation(phys, torch.as_tensor(p, dtype=torch.float64).expand(len(steps), -1))
    axes = fig.subplots(1, len(steps))
    for ax, k, xi, v in zip(axes, steps, phys.numpy(), V.numpy()):
        problem.plot(ax, p, xi[None])
        ax.set_title(f"k={k}\nV={v:.3g}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
