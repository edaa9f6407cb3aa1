"""A parametric NLP in lifted form, wrapped once per process and solved from any guess."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import SolveResult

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
    """One solver for all instances of a problem (y enters as CasADi parameters)."""

    def __init__(self, nlp: LiftedNLP, *, method: str = "ipopt", options: dict | None = None):
        if method not in METHODS:
            raise ValueError(f"solver method must be one of {METHODS}, got {method!r}")
        opts = dict(IPOPT_DEFAULTS if method == "ipopt" else SQP_DEFAULTS)
        opts.update(options or {})
        self.method = method
        self.nlp = nlp
        self._solver = ca.nlpsol("solver", method, {"x": nlp.w, "p": nlp.p, "f": nlp.f, "g": nlp.g}, opts)

    def solve(self, p: np.ndarray, x0: np.ndarray) -> SolveResult:
        """Solve instance p from initial guess x0 (physical units, stored order).

        The guess is clipped into the box bounds; lifted states start from a roll-out.
        """
        nlp = self.nlp
        w0 = np.clip(nlp.init_w(np.asarray(x0, float), np.asarray(p, float)), nlp.lbw, nlp.ubw)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        try:
            sol = self._solver(x0=w0, p=p, lbx=nlp.lbw, ubx=nlp.ubw, lbg=nlp.lbg, ubg=nlp.ubg)
            stats = self._solver.stats()
            w = np.asarray(sol["x"]).ravel()
            status = str(stats.get("return_status", "unknown"))
            success = bool(stats.get("success", False))
            iters = int(stats.get("iter_count", -1))
            obj = float(sol["f"])
        except Exception as exc:  # a failed solve is recorded, never fatal
            w, status, success, iters, obj = (
                np.full(nlp.w.numel(), np.nan),
                f"exception: {exc}",
                False,
                -1,
                float("nan"),
            )
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        return SolveResult(
            x=w[: nlp.x_dim].copy(),
            objective=obj,
            status=status,
            success=success,
            iterations=iters,
            cpu_s=cpu,
            wall_s=wall,
        )


def hinge(value):
    """max(value, 0) for CasADi expressions."""
    return ca.fmax(value, 0)
