"""Parallel NLP solving: one parametric solver per worker process, results in task order."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import re
import threading
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from trajdiff.problems import SolveResult, get_problem, problem_from
from trajdiff.problems.nlp import FallbackSolver

if TYPE_CHECKING:
    from trajdiff.infra.config import Params


@dataclass(frozen=True)
class SolverSpec:
    """Everything a worker needs to rebuild the solver: problem name/options and NLP options.

    `implementation` ('module:Class') lets a worker process import a problem registered outside the package.
    `options` is a JSON object of CasADi nlpsol options for `method` (a warm-start menu entry: solver.settings in
    params), merged over the method's defaults (problems.nlp); the plugin's own options may be nested under its
    name ({"ipopt": {"mu_init": 1e-4}} is "ipopt.mu_init", the form params can sweep). With `fallback` a failed
    solve is redone by IPOPT defaults from the same guess (nlp.FallbackSolver). JSON keeps the spec hashable for
    the workers' solver cache.
    """

    problem: str
    problem_kwargs: tuple = ()
    method: str = "ipopt"
    max_iter: int = 500
    implementation: str | None = None
    tie_break: str = "none"  # data generation's second phase (nlp.ParametricSolver); warm starts never use it
    options: str = "{}"
    fallback: bool = False

    @classmethod
    def for_problem(
        cls,
        problem,
        *,
        method: str = "ipopt",
        max_iter: int = 500,
        tie_break: str = "none",
        options: dict | None = None,
        fallback: bool = False,
    ) -> SolverSpec:
        """The spec that rebuilds this very problem (its class and constructor options) in a worker."""
        opts = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in problem.options().items()))
        impl = f"{type(problem).__module__}:{type(problem).__qualname__}"
        flat = dict(options or {})
        flat.update({f"{method}.{k}": v for k, v in flat.pop(method, {}).items()})
        return cls(
            problem=problem.name,
            problem_kwargs=opts,
            method=method,
            max_iter=max_iter,
            implementation=impl,
            tie_break=tie_break,
            options=json.dumps(flat, sort_keys=True),
            fallback=fallback,
        )

    def build(self):
        """The solver: ParametricSolver, or FallbackSolver around it when `fallback` is set."""
        problem = get_problem(self.problem, implementation=self.implementation, **dict(self.problem_kwargs))
        key = "ipopt.max_iter" if self.method == "ipopt" else "max_iter"
        options = {key: self.max_iter, **json.loads(self.options)}
        solver = problem.build_solver(method=self.method, options=options, tie_break=self.tie_break)
        if not self.fallback:
            return solver
        return FallbackSolver(solver, problem.build_solver(options={"ipopt.max_iter": self.max_iter}))


def check_spec(spec: SolverSpec, where: str) -> None:
    """Build the spec's solver once here, so that a bad option is one clear error before any solve.

    Raises:
        ValueError: naming `where` (e.g. 'solver.settings.ipopt_warm') and CasADi's reason (an unknown plugin or
            option, a wrong option type).
    """
    try:
        spec.build()
    except (RuntimeError, NotImplementedError, TypeError, ValueError) as err:
        reason = re.sub(r"^\S*\.(cpp|hpp):\d+:\s*", "", str(err).strip().splitlines()[-1])
        raise ValueError(f"{where}: CasADi cannot build this {spec.method} solver: {reason}") from None


class _WorkerState:
    """The solvers this worker process built, one per spec (at start-up, or at a spec's first task)."""

    solvers: dict = {}
    lock = threading.Lock()  # IPOPT + MUMPS is not thread-safe: one solve per process at a time

    @classmethod
    def solver(cls, spec: SolverSpec):
        if spec not in cls.solvers:
            cls.solvers[spec] = spec.build()
        return cls.solvers[spec]


def init_worker(specs: tuple[SolverSpec, ...]) -> None:
    """A worker process's initializer: one thread, and each spec's solver built before the first task."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for spec in specs:
        _WorkerState.solver(spec)


def solve_chunk(chunk: list[tuple[SolverSpec, np.ndarray, np.ndarray]]) -> list[SolveResult]:
    """Solve (spec, p, x0) tasks in this worker, in order, each with its spec's cached solver."""
    return [_WorkerState.solver(spec).solve(p, x0) for spec, p, x0 in chunk]


def _solve_chunk_locked(chunk: list[tuple[SolverSpec, np.ndarray, np.ndarray]]) -> list[SolveResult]:
    """A Dask task: solve the chunk with this worker process's solvers (built at their spec's first task)."""
    with _WorkerState.lock:
        return solve_chunk(chunk)


def failed_result(x_dim: int, why: str) -> SolveResult:
    """The result recorded for a solve that never returned (a crashed worker, an exception): NaN x, status `why`."""
    return SolveResult(
        x=np.full(x_dim, np.nan),
        objective=float("nan"),
        status=why,
        success=False,
        iterations=-1,
        cpu_s=0.0,
        wall_s=0.0,
    )


def solver_spec(params: Params, name: str, *, max_iter: int | None = None, tie_break: str = "none") -> SolverSpec:
    """How a worker rebuilds this problem's NLP solver (tie_break: generate's second phase, data only)."""
    return SolverSpec.for_problem(
        problem_from(params, name),
        method=params.solver.method,
        max_iter=max_iter or params.generate[name].max_iter,
        tie_break=tie_break,
    )


def solve_many(
    spec: SolverSpec | Sequence[SolverSpec],
    params: np.ndarray,
    guesses: np.ndarray,
    *,
    workers: int = 1,
    chunk_size: int = 8,
    desc: str = "solve",
    progress: bool = True,
    cluster: str | None = None,
) -> list[SolveResult]:
    """Solve task i = (params[i], guesses[i]) for all i, in parallel processes.

    Args:
        spec: how to build the solver in each worker; or one spec per task (e.g. each arm's own solver setting),
            each worker building every distinct spec once.
        params: [T, P] physical instance parameters; guesses: [T, D] initial x.
        workers: number of processes (1 = solve in this process; results are identical).
        cluster: address of a Dask distributed scheduler (e.g. tcp://host:8786); when given, the
            chunks run on its workers instead of local processes, with the same results.
    Returns:
        T SolveResults in task order. A solve that raises or crashes its worker is
        recorded with success=False and a status saying why; it never stops the batch.
    """
    params, guesses = np.asarray(params, float), np.asarray(guesses, float)
    if len(params) != len(guesses):
        raise ValueError(f"params ({len(params)}) and guesses ({len(guesses)}) differ in length")
    specs = [spec] * len(params) if isinstance(spec, SolverSpec) else list(spec)
    if len(specs) != len(params):
        raise ValueError(f"{len(specs)} solver specs for {len(params)} tasks")
    distinct = tuple(dict.fromkeys(specs))
    tasks = list(zip(specs, params, guesses))
    chunks = [tasks[i : i + chunk_size] for i in range(0, len(tasks), chunk_size)]
    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, mininterval=1.0)
    results: list[list[SolveResult] | None] = [None] * len(chunks)
    if cluster:
        results = _run_dask(chunks, cluster, bar)
    elif workers == 1:
        solvers = {s: s.build() for s in distinct}
        for i, chunk in enumerate(chunks):
            results[i] = [solvers[s].solve(p, x0) for s, p, x0 in chunk]
            bar.update(len(chunk))
    else:
        # A worker crash breaks the whole pool: the unfinished chunks get one more pool;
        # chunks that fail in that second pool too are recorded as crashed.
        pending = _run_pool(distinct, chunks, list(range(len(chunks))), results, workers, bar)
        if len(pending) == len(chunks):
            raise RuntimeError(
                f"no worker process of {workers} could solve anything (they died at start-up?); "
                "run with workers=1 to see the error"
            )
        if pending:
            pending = _run_pool(distinct, chunks, pending, results, workers, bar)
        for i in pending:
            results[i] = [failed_result(guesses.shape[1], "crashed: worker process died") for _ in chunks[i]]
            bar.update(len(chunks[i]))
    bar.close()
    return [r for chunk in results for r in chunk]


def _run_dask(chunks, address, bar) -> list[list[SolveResult]]:
    """Run every chunk on a Dask cluster; results come back in chunk order."""
    try:
        from distributed import Client, as_completed
    except ImportError as err:
        raise RuntimeError(
            "a cluster address was given but dask.distributed is not installed (pip install 'trajdiff[cluster]')"
        ) from err
    with Client(address, timeout=60) as client:
        futures = client.map(_solve_chunk_locked, chunks, pure=False)
        sizes = {f.key: len(c) for f, c in zip(futures, chunks)}
        for fut in as_completed(futures):
            bar.update(sizes[fut.key])
        return client.gather(futures)


def _run_pool(specs, chunks, pending, results, workers, bar) -> list[int]:
    """Run the pending chunks in a fresh pool; returns those lost to a broken pool."""
    ctx = mp.get_context("spawn")
    lost = []
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=init_worker, initargs=(specs,))
    try:
        futures = {i: pool.submit(solve_chunk, chunks[i]) for i in pending}
        for i, fut in futures.items():
            try:
                results[i] = fut.result()
            except BrokenProcessPool:
                lost.append(i)
                continue
            except Exception as exc:  # noqa: BLE001 - recorded, never fatal
                results[i] = [failed_result(len(chunks[i][0][2]), f"exception: {exc}") for _ in chunks[i]]
            bar.update(len(chunks[i]))
    except BaseException:  # interrupted (Ctrl-C, SIGTERM): stop the workers now, not after the queue drains
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return lost
