"""Benchmark problems: a registry from name to Problem class, open to problems defined outside the package."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from trajdiff.problems.base import FEASIBLE_TOL, Normaliser, Problem
from trajdiff.problems.nlp import SolveResult

if TYPE_CHECKING:
    from trajdiff.infra.config import Params

PROBLEMS: dict[str, type[Problem]] = {}


def register_problem(cls: type[Problem]) -> type[Problem]:
    """Register a Problem subclass under its `name` (usable as a class decorator); returns the class.

    Raises:
        ValueError: the name is taken by another class, or the class is not a Problem.
    """
    if not (isinstance(cls, type) and issubclass(cls, Problem)):
        raise ValueError(f"{cls!r} is not a trajdiff.problems.Problem subclass")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"{cls.__name__}.name must be an identifier, got {name!r}")
    if PROBLEMS.get(name, cls) is not cls:
        raise ValueError(f"problem name {name!r} is taken by {PROBLEMS[name].__module__}.{PROBLEMS[name].__name__}")
    PROBLEMS[name] = cls
    return cls


def import_problem(implementation: str) -> type[Problem]:
    """Import and register the Problem class named 'package.module:ClassName' (the plugin route)."""
    module, sep, attr = implementation.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"a problem implementation is 'module:Class', got {implementation!r}")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"cannot import problem implementation {implementation!r}: {err}") from None
    return register_problem(cls)


def problem_class(name: str, implementation: str | None = None) -> type[Problem]:
    """The class of problem `name`: a registered one, or imported from `implementation` ('module:Class')."""
    if implementation:
        cls = import_problem(implementation)
        if cls.name != name:
            raise ValueError(f"{implementation} defines problem {cls.name!r}, not {name!r}")
        return cls
    if name not in PROBLEMS:
        raise ValueError(
            f"unknown problem {name!r}; registered: {sorted(PROBLEMS)} "
            f"(a problem of your own: params problem.{name}.implementation: 'module:Class')"
        )
    return PROBLEMS[name]


def get_problem(name: str, *, implementation: str | None = None, **kwargs) -> Problem:
    """Build the named problem with its keyword options (e.g. n_steps)."""
    return problem_class(name, implementation)(**kwargs)


def problem_from(params: Params, name: str) -> Problem:
    """The named problem with the options of params.problem.<name> (its implementation imported if named there)."""
    if name not in params.problems:
        raise SystemExit(f"problem {name!r} is not in params.problems {list(params.problems)}")
    try:
        return get_problem(name, **params.problem[name].model_dump())
    except ValueError as err:
        raise SystemExit(f"problem {name!r}: {err}") from None


# The built-in benchmarks register themselves on import.
from trajdiff.problems import tabletop, twocar  # noqa: E402,F401

__all__ = [
    "FEASIBLE_TOL",
    "Normaliser",
    "Problem",
    "SolveResult",
    "PROBLEMS",
    "get_problem",
    "import_problem",
    "problem_class",
    "problem_from",
    "register_problem",
]
