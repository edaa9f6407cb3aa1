"""A parametric NLP in lifted form, wrapped once per process and solved from any guess."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

IPOPT_DEFAULTS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.max_iter": 500,
    "ipopt.tol": 1e-6,
    "ipopt.constr_viol_tol": 1e-6,
    "ipopt.linear_solver": "mumps",
}
SQP_DEFAULTS = {
    "qpsol": "qpoases",
    "qpsol_options": {"printLevel": "none", "error_on_fail": False},
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "max_iter": 100,
    "error_on_fail": False,
}
METHODS = ("ipopt", "sqpmethod")
# Second, data-only phase that picks one optimum per homotopy class (issue #10): t_f fixed at the phase-1 optimum.
TIE_BREAKS = ("none", "effort", "smooth")


@dataclass
class SolveResult:
    """What one NLP solve returns: x in the stored order, and how the solve went."""

    x: np.ndarray
    objective: float
    status: str
    success: bool
    iterations: int
    cpu_s: float
    wall_s: float
    tie_break: str = ""  # the data-only second phase's IPOPT status, "failed: <status>" if it kept phase 1; "" if none
    fallback: bool = False  # the menu's solver failed and IPOPT defaults solved from the same guess (FallbackSolver)


def tie_break_objective(w: ca.SX, *, x_dim: int, n_channels: int, kind: str) -> ca.SX:
    """The phase-2 objective over the controls u = w[1:x_dim] (column n = the C controls of step n).

    effort: mean u^2 (least control effort); smooth: mean (u_{n+1} - u_n)^2 + 0.1 mean u^2 (smooth controls,
    with a little effort so that the optimum is unique).
    """
    if kind not in TIE_BREAKS[1:]:
        raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {kind!r}")
    u = ca.reshape(w[1:x_dim], n_channels, (x_dim - 1) // n_channels)
    effort = ca.sumsqr(u) / u.numel()
    if kind == "effort":
        return effort
    du = u[:, 1:] - u[:, :-1]
    return ca.sumsqr(du) / du.numel() + 0.1 * effort


@dataclass
class LiftedNLP:
    """Symbolic pieces of a lifted transcription.

    w: all decision variables (x = (t_f, controls) first, then lifted states);
    p: the instance parameters; f: objective; g with bounds lbg/ubg; lbw/ubw: box bounds.
    init_w: numeric map (x [D], p [P]) -> w0, rolling the dynamics out from the controls.
    """

    w: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbg: np.ndarray
    ubg: np.ndarray
    lbw: np.ndarray
    ubw: np.ndarray
    x_dim: int
    init_w: Callable[[np.ndarray, np.ndarray], np.ndarray]


class ParametricSolver:
    """One solver for all instances of a problem (y enters as CasADi parameters).

    With tie_break != "none" (data generation only) every successful solve is followed by a second solve from its
    optimum with t_f fixed at the optimum's value, minimising `tie_break_objective` under the same constraints: of
    the many optima with equal t_f (e.g. the two-car's non-critical car, whose controls min t_f leaves free) it
    keeps the one of least effort or smoothest controls. A failed second phase keeps the first phase's optimum.
    """

    def __init__(
        self,
        nlp: LiftedNLP,
        *,
        method: str = "ipopt",
        options: dict | None = None,
        tie_break: str = "none",
        n_channels: int | None = None,
    ):
        if method not in METHODS:
            raise ValueError(f"solver method must be one of {METHODS}, got {method!r}")
        if tie_break not in TIE_BREAKS:
            raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")
        opts = dict(IPOPT_DEFAULTS if method == "ipopt" else SQP_DEFAULTS)
        opts.update(options or {})
        self.method = method
        self.nlp = nlp
        self.tie_break = tie_break
        self._solver = ca.nlpsol("solver", method, {"x": nlp.w, "p": nlp.p, "f": nlp.f, "g": nlp.g}, opts)
        self._phase2 = None
        if tie_break != "none":
            if n_channels is None:
                raise ValueError("a tie-break phase needs n_channels (controls per step)")
            f2 = tie_break_objective(nlp.w, x_dim=nlp.x_dim, n_channels=n_channels, kind=tie_break)
            self._phase2 = ca.nlpsol("tie_break", method, {"x": nlp.w, "p": nlp.p, "f": f2, "g": nlp.g}, opts)

    def _run(self, solver, w0, p, lbw, ubw):
        """One nlpsol call -> (w, status, success, iterations, objective); an exception is a failed solve."""
        nlp = self.nlp
        try:
            sol = solver(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=nlp.lbg, ubg=nlp.ubg)
            stats = solver.stats()
            return (
                np.asarray(sol["x"]).ravel(),
                str(stats.get("return_status", "unknown")),
                bool(stats.get("success", False)),
                int(stats.get("iter_count", -1)),
                float(sol["f"]),
            )
        except Exception as exc:  # a failed solve is recorded, never fatal
            return np.full(nlp.w.numel(), np.nan), f"exception: {exc}", False, -1, float("nan")

    def solve(self, p: np.ndarray, x0: np.ndarray) -> SolveResult:
        """Solve instance p from initial guess x0 (physical units, stored order).

        The guess is clipped into the box bounds; lifted states start from a roll-out.
        """
        nlp = self.nlp
        w0 = np.clip(nlp.init_w(np.asarray(x0, float), np.asarray(p, float)), nlp.lbw, nlp.ubw)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        w, status, success, iters, obj = self._run(self._solver, w0, p, nlp.lbw, nlp.ubw)
        tie_break = ""
        if self._phase2 is not None and success:
            lbw, ubw = nlp.lbw.copy(), nlp.ubw.copy()
            lbw[0] = ubw[0] = w[0]  # t_f stays exactly at the phase-1 optimum
            w2, status2, success2, iters2, _ = self._run(self._phase2, np.clip(w, lbw, ubw), p, lbw, ubw)
            tie_break = status2 if success2 else f"failed: {status2}"
            if success2:
                w, iters = w2, iters + iters2
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        return SolveResult(
            x=w[: nlp.x_dim].copy(),
            objective=obj,
            status=status,
            success=success,
            iterations=iters,
            cpu_s=cpu,
            wall_s=wall,
            tie_break=tie_break,
        )


class FallbackSolver:
    """A solver of the warm-start menu with a safety net: a solve that fails is redone from the same guess by the
    fallback solver (IPOPT defaults). The result's times and iterations are the sum of both solves, its status
    says what happened ("<first status> -> fallback: <second status>") and `fallback` is True.
    """

    def __init__(self, primary, fallback):
        self.primary, self.fallback = primary, fallback
        self.nlp = primary.nlp

    def solve(self, p: np.ndarray, x0: np.ndarray) -> SolveResult:
        first = self.primary.solve(p, x0)
        if first.success:
            return first
        second = self.fallback.solve(p, x0)
        return replace(
            second,
            status=f"{first.status} -> fallback: {second.status}",
            iterations=max(first.iterations, 0) + second.iterations,
            cpu_s=first.cpu_s + second.cpu_s,
            wall_s=first.wall_s + second.wall_s,
            fallback=True,
        )


def hinge(value):
    """max(value, 0) for CasADi expressions."""
    return ca.fmax(value, 0)
