"""The pipeline's figures: violation ECDFs and histograms, warm-start time ECDFs, samples, ground-truth curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from trajdiff import arms
from trajdiff.evaluation.paper_tables import ecdf
from trajdiff.infra.io import new_figure, save_figure
from trajdiff.problems import FEASIBLE_TOL, PROBLEMS


def problem_label(name: str) -> str:
    """A problem's heading: its class's label if registered, else the name."""
    return PROBLEMS[name].label if name in PROBLEMS else name


def _ecdf_axis(ax, groups: dict, *, xlabel: str, floor: float) -> None:
    for m, v in groups.items():
        x, y = ecdf(v, floor=floor)
        ax.step(x, y, where="post", color=arms.color(m), label=f"{arms.label(m)} (n={len(x)})")
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("empirical CDF")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def violation_cdf_figure(samples: pd.DataFrame, path, *, title: str = "", floor: float = 1e-6) -> Path:
    """ECDF of V per method (log x, V clipped at floor), the feasibility threshold dashed."""
    fig = new_figure(figsize=(6, 4))
    ax = fig.subplots()
    groups = {m: samples.violation[samples.method == m].to_numpy() for m in arms.ordered(samples.method.unique())}
    _ecdf_axis(ax, groups, xlabel=f"constraint violation V (clipped at {floor:g})", floor=floor)
    ax.axvline(FEASIBLE_TOL, ls="--", color="k", lw=0.8)
    ax.set_title(title)
    return save_figure(fig, path)


def violation_hist_figure(samples: pd.DataFrame, path, *, title: str = "", floor: float = 1e-6, bins: int = 40) -> Path:
    """Histogram of log10 V per method (V clipped at floor)."""
    fig = new_figure(figsize=(6, 4))
    ax = fig.subplots()
    logv = np.log10(np.clip(samples.violation.to_numpy(float), floor, None))
    edges = np.linspace(np.nanmin(logv), np.nanmax(logv) + 1e-9, bins + 1)
    for m in arms.ordered(samples.method.unique()):
        ax.hist(
            logv[(samples.method == m).to_numpy()],
            bins=edges,
            histtype="step",
            lw=1.5,
            color=arms.color(m),
            label=arms.label(m),
        )
    ax.axvline(np.log10(FEASIBLE_TOL), ls="--", color="k", lw=0.8)
    ax.set_xlabel(f"log10 V (clipped at {floor:g})")
    ax.set_ylabel("samples")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def solve_time_cdf_figure(warm: pd.DataFrame, path, *, title: str = "") -> Path:
    """ECDF of the total warm-start time of converged runs per method (log x)."""
    fig = new_figure(figsize=(6, 4))
    ax = fig.subplots()
    ok = warm[warm.converged.astype(bool)]
    groups = {m: ok.total_time_s[ok.method == m].to_numpy() for m in arms.ordered(warm.method.unique())}
    _ecdf_axis(ax, groups, xlabel="sampling + solve time of converged runs [s]", floor=1e-4)
    ax.set_title(title)
    return save_figure(fig, path)


def samples_figure(
    problem, samples: pd.DataFrame, p_by_id: dict, path, *, seed: int = 0, n_setups: int = 3, rows=None
) -> Path:
    """The paper's Figs. 7-8: rows constrained / vanilla, columns the first test set-ups, all samples of one seed.

    Args:
        problem: the Problem (its plot draws the instance and trajectories); samples: rows with x;
        p_by_id: {problem_id: p}; seed: the model seed shown; n_setups: columns.
    Returns:
        the written PNG path. Tabletop samples are blue when feasible, grey otherwise; two-car samples
        use the problem's car colours, the feasible count is in each title.
    """
    if rows is None:  # the trained arms
        rows = [m for m in arms.ordered(samples.method.unique()) if m in arms.ARMS and arms.ARMS[m].trained]
    rows = [m for m in rows if m in set(samples.method)]
    s = samples[samples.method.isin(rows) & (samples.model_seed == seed)]
    common = set.intersection(*(set(s.problem_id[s.method == m]) for m in rows)) if rows else set()
    ids = sorted(common & set(p_by_id))[:n_setups]
    fig = new_figure(figsize=(4 * max(len(ids), 1), 4 * max(len(rows), 1)))
    axes = np.atleast_2d(fig.subplots(max(len(rows), 1), max(len(ids), 1), squeeze=False))
    for i, m in enumerate(rows):
        for j, pid in enumerate(ids):
            g = s[(s.method == m) & (s.problem_id == pid)]
            xs, feas = np.stack(g.x.to_numpy()), (g.violation < FEASIBLE_TOL).to_numpy()
            kw = {"colors": ["tab:blue" if f else "0.55" for f in feas]} if problem.draws_candidates else {}
            problem.plot(axes[i, j], p_by_id[pid], xs, **kw)
            axes[i, j].set_title(
                f"{arms.label(m)} · set-up {j + 1} (id {pid}) · {int(feas.sum())}/{len(feas)} feasible", fontsize=9
            )
    return save_figure(fig, path)


def gt_curves_figure(curves: dict, path) -> Path:
    """Both problems' ground-truth violation curves side by side (paper Fig. 4): mean V, 2.5-97.5 % band, log y."""
    fig = new_figure(figsize=(6 * max(len(curves), 1), 4))
    axes = np.atleast_1d(fig.subplots(1, max(len(curves), 1), squeeze=False)[0])
    for ax, (name, c) in zip(axes, curves.items()):
        ax.fill_between(c.t, c.q025.clip(lower=1e-6), c.q975.clip(lower=1e-6), alpha=0.3, label="2.5-97.5 % of V")
        ax.plot(c.t, c["mean"].clip(lower=1e-6), lw=1.5, label="mean V")
        ax.set_yscale("log")
        ax.set_xlabel("diffusion step k")
        ax.set_ylabel("ground-truth violation V")
        ax.set_title(problem_label(name))
        ax.legend(fontsize=8)
    return save_figure(fig, path)
