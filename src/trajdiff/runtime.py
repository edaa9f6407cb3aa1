"""Process set-up shared by the stage scripts: params, problem construction, threads, device."""
from __future__ import annotations

import os

import torch

from .config import Params, ParamsError
from .config import load_params as _load_params
from .problems import Problem, get_problem
from .solve import SolverSpec


def load_params(path: str = "params.yaml") -> Params:
    """params.yaml validated, for a stage script: a bad value stops it with the message only (exit code 1)."""
    try:
        return _load_params(path)
    except ParamsError as err:
        raise SystemExit(f"{path}: {err}") from None


def problem_from(params: Params, name: str) -> Problem:
    """The named problem with the options of params.problem.<name>."""
    if name not in params.problems:
        raise SystemExit(f"problem {name!r} is not in params.problems {list(params.problems)}")
    return get_problem(name, **params.problem[name].model_dump())


def solver_spec(params: Params, name: str, *, max_iter: int | None = None) -> SolverSpec:
    """How a worker rebuilds this problem's NLP solver."""
    opts = tuple(sorted((k, tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in params.problem[name].model_dump().items()))
    return SolverSpec(problem=name, problem_kwargs=opts, method=params.solver.method,
                      max_iter=max_iter or params.generate[name].max_iter)


def cluster_address() -> str | None:
    """TRAJDIFF_CLUSTER: a Dask scheduler address for the solves (not a tracked param: it
    changes where work runs, never its results)."""
    return os.environ.get("TRAJDIFF_CLUSTER") or None


def set_threads(n: int) -> None:
    """Torch intra-op threads (and OpenMP for child libraries)."""
    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    torch.set_num_threads(n)


def device() -> torch.device:
    """CUDA when present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


__all__ = ["Params", "cluster_address", "load_params", "problem_from", "solver_spec", "set_threads", "device"]
