"""Benchmark problems: a registry from name to Problem."""
from __future__ import annotations

from .base import FEASIBLE_TOL, Normaliser, Problem, SolveResult
from .tabletop import Tabletop
from .twocar import TwoCar

PROBLEMS = {"tabletop": Tabletop, "twocar": TwoCar}


def get_problem(name: str, **kwargs) -> Problem:
    """Build the named problem with its keyword options (e.g. n_steps)."""
    if name not in PROBLEMS:
        raise ValueError(f"unknown problem {name!r}; allowed: {sorted(PROBLEMS)}")
    return PROBLEMS[name](**kwargs)


__all__ = ["FEASIBLE_TOL", "Normaliser", "Problem", "SolveResult", "PROBLEMS", "get_problem"]
