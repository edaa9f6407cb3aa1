"""Process set-up shared by the stage scripts: logging, params, threads, device."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from trajdiff.infra.config import Params, ParamsError
from trajdiff.infra.config import load_params as _load_params
from trajdiff.infra.io import InputError
from trajdiff.infra.logs import setup_logging

if TYPE_CHECKING:
    import torch


def load_params(path: str = "params.yaml") -> Params:
    """params.yaml validated, for a stage script: a bad value stops it with the message only (exit code 1)."""
    try:
        return _load_params(path)
    except ParamsError as err:
        raise SystemExit(f"{path}: {err}") from None


def run_stage(main) -> None:
    """Run a stage script's main(): a bad input file stops it with the message only (exit code 1), no traceback.

    The project's MLflow store is checked first (store.check_store), so a copied project's store points at its
    own artifacts, and one that keeps them elsewhere stops the stage before it writes anything.

    Args:
        main: the stage's main function; it raises io.InputError (e.g. DataError) or ParamsError naming the file.
    """
    from trajdiff.infra.runinfo import mark_main
    from trajdiff.infra.store import check_store

    mark_main()  # the stage's start-up so far: its imports
    try:
        check_store()  # a store that is not this project's: one line, before the stage writes anything
        main()
    except (InputError, ParamsError) as err:
        raise SystemExit(str(err)) from None


def cluster_address() -> str | None:
    """TRAJDIFF_CLUSTER: a Dask scheduler address for the solves (not a tracked param: it
    changes where work runs, never its results)."""
    return os.environ.get("TRAJDIFF_CLUSTER") or None


def set_threads(n: int) -> None:
    """Torch intra-op threads (and OpenMP for child libraries)."""
    import torch

    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    torch.set_num_threads(n)


def device(params: Params | None = None) -> torch.device:
    """The device params.runtime.device names (auto, or no params: CUDA when present, else the CPU).

    Raises:
        SystemExit: runtime.device is cuda and no CUDA device is present.
    """
    import torch

    want = params.runtime.device if params is not None else "auto"
    if want == "cuda" and not torch.cuda.is_available():
        raise SystemExit("runtime.device is cuda, but torch sees no CUDA device (use auto or cpu)")
    return torch.device("cuda" if want != "cpu" and torch.cuda.is_available() else "cpu")


def set_up(params: Params) -> torch.device:
    """A torch stage's process set-up: threads of params.runtime, then its device."""
    set_threads(params.runtime.threads)
    return device(params)


__all__ = [
    "Params",
    "cluster_address",
    "device",
    "load_params",
    "run_stage",
    "set_threads",
    "set_up",
    "setup_logging",
]
