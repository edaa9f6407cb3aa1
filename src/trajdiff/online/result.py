"""What an online call returns: the distinct optima it found and when, as a table and as a figure."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from trajdiff.problems import FEASIBLE_TOL, Problem


@dataclass
class Optimum:
    """One distinct locally optimal solution found online."""

    x: np.ndarray
    objective: float
    violation: float
    found_after_s: float  # wall seconds from the call's start (sampling included)


@dataclass
class OnlineResult:
    """What one online call found, and when.

    Attributes:
        optima: the distinct feasible local optima, best objective first.
        n_candidates: candidates sampled (and solved from); n_converged: solves that converged.
        sample_s: wall seconds of the sampling (model loading included).
        load_s: wall seconds of loading the model file, part of sample_s (0.0 for uniform guesses or a LoadedModel).
        total_s: wall seconds of the whole call.
        time_to_first_feasible_s: wall seconds to the first feasible *solve* (None: none).
        candidates: the starts handed to the solver, physical [n_candidates, D] (projected when project_steps > 0).
        project_steps, project_lr: the terminal projection's Adam steps (0: none) and step size.
        project_s: wall seconds of the projection (0.0 without one).
        guide: the violation guidance the model's sampling used ({"last_steps", "scale", "max_move"}), or None.
        candidate_violation: V of each candidate before any solve [n_candidates], with a projection or a guidance
            (None without either: the raw samples are not checked).
        n_feasible_before_solve: candidates with V < FEASIBLE_TOL before any solve (None without either).
        time_to_first_feasible_candidate_s: sampling + projection wall seconds when any candidate is feasible
            before any solve (sampling and projection are batched: all candidates are ready at once), else None.
    """

    optima: list[Optimum]
    n_candidates: int
    n_converged: int
    sample_s: float
    total_s: float
    time_to_first_feasible_s: float | None
    candidates: np.ndarray = field(repr=False, default=None)
    load_s: float = 0.0
    project_steps: int = 0
    project_lr: float | None = None
    project_s: float = 0.0
    guide: dict | None = None
    candidate_violation: np.ndarray | None = field(repr=False, default=None)
    n_feasible_before_solve: int | None = None
    time_to_first_feasible_candidate_s: float | None = None

    def table(self) -> str:
        """The optima, one per line, then (with a projection) the candidates' feasibility, then a summary."""
        lines = [f"{'#':>3s} {'t_f (objective)':>16s} {'violation':>10s} {'found after s':>14s}"]
        for i, o in enumerate(self.optima):
            lines.append(f"{i:3d} {o.objective:16.4f} {o.violation:10.2e} {o.found_after_s:14.3f}")
        if self.n_feasible_before_solve is not None:
            ready, steps = self.time_to_first_feasible_candidate_s, []
            if self.guide:
                g = self.guide
                steps.append(f"the guidance (last {g['last_steps']} steps, scale {g['scale']:g})")
            if self.project_steps > 0:
                steps.append(
                    f"the projection ({self.project_steps} Adam steps at most, lr {self.project_lr:g}, "
                    f"{self.project_s:.3f} s)"
                )
            lines.append(
                f"before any solve: {self.n_feasible_before_solve}/{self.n_candidates} candidates feasible "
                f"(V < {FEASIBLE_TOL:g}) after {' and '.join(steps)}; first feasible candidate after "
                + ("none" if ready is None else f"{ready:.3f} s (sampling + projection)")
            )
        first = "none" if self.time_to_first_feasible_s is None else f"{self.time_to_first_feasible_s:.3f} s"
        best = f", the best (t_f {self.optima[0].objective:.4f}) after {self.optima[0].found_after_s:.3f} s"
        lines.append(
            f"{len(self.optima)} distinct optima from {self.n_converged}/{self.n_candidates} converged starts; "
            f"sampling {self.sample_s:.3f} s (model loading {self.load_s:.3f} s), first feasible after {first}"
            f"{best if self.optima else ''}, total {self.total_s:.3f} s"
        )
        return "\n".join(lines)


def distinct_optima(problem: Problem, p, found, dedupe_tol: float) -> tuple[list[Optimum], float | None]:
    """The distinct feasible optima of the solves (best objective first), and when the first feasible one came."""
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
    optima.sort(key=lambda o: o.objective)
    return optima, first


def plot_result(problem: Problem, p: np.ndarray, result: OnlineResult, path: Path) -> Path:
    """PNG: candidates (thin grey) and the distinct optima (coloured) on the instance."""
    from trajdiff.infra.io import new_figure, save_figure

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
