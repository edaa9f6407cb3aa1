"""Parallel NLP solving: one parametric solver per worker process, results in task order."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from .problems import SolveResult, get_problem


@dataclass(frozen=True)
class SolverSpec:
    """Everything a worker needs to rebuild the solver: problem name/options and NLP options.

    `implementation` ('module:Class') lets a worker process import a problem registered outside the package.
    """

    problem: str
    problem_kwargs: tuple = ()
    method: str = "ipopt"
    max_iter: int = 500
    implementation: str | None = None
    tie_break: str = "none"  # data generation's second phase (nlp.ParametricSolver); warm starts never use it

    @classmethod
    def for_problem(cls, problem, *, method: str = "ipopt", max_iter: int = 500, tie_break: str = "none") -> SolverSpec:
        """The spec that rebuilds this very problem (its class and constructor options) in a worker."""
        opts = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in problem.options().items()))
        impl = f"{type(problem).__module__}:{type(problem).__qualname__}"
        return cls(
            problem=problem.name,
            problem_kwargs=opts,
            method=method,
            max_iter=max_iter,
            implementation=impl,
            tie_break=tie_break,
        )

    def build(self):
        problem = get_problem(self.problem, implementation=self.implementation, **dict(self.problem_kwargs))
        key = "ipopt.max_iter" if self.method == "ipopt" else "max_iter"
        return problem.build_solver(method=self.method, options={key: self.max_iter}, tie_break=self.tie_break)


class _WorkerState:
    """The solver this worker process built once (at start-up, or at its first Dask task)."""

    solver = None
    spec = None
    lock = threading.Lock()  # IPOPT + MUMPS is not thread-safe: one solve per process at a time


def _init_worker(spec: SolverSpec) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WorkerState.solver = spec.build()


def _solve_chunk(chunk: list[tuple[np.ndarray, np.ndarray]]) -> list[SolveResult]:
    return [_WorkerState.solver.solve(p, x0) for p, x0 in chunk]


def _solve_chunk_for(spec: SolverSpec, chunk: list[tuple[np.ndarray, np.ndarray]]) -> list[SolveResult]:
    """A Dask task: build (once per worker process) the solver for spec, then solve the chunk."""
    with _WorkerState.lock:
        if _WorkerState.spec != spec:
            _WorkerState.solver, _WorkerState.spec = spec.build(), spec
        return _solve_chunk(chunk)


def _failed(x_dim: int, why: str) -> SolveResult:
    return SolveResult(
        x=np.full(x_dim, np.nan),
        objective=float("nan"),
        status=why,
        success=False,
        iterations=-1,
        cpu_s=0.0,
        wall_s=0.0,
    )


def solve_many(
    spec: SolverSpec,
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
        spec: how to build the solver in each worker.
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
    tasks = list(zip(params, guesses))
    chunks = [tasks[i : i + chunk_size] for i in range(0, len(tasks), chunk_size)]
    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, mininterval=1.0)
    results: list[list[SolveResult] | None] = [None] * len(chunks)
    if cluster:
        results = _run_dask(spec, chunks, cluster, bar)
    elif workers == 1:
        solver = spec.build()
        for i, chunk in enumerate(chunks):
            results[i] = [solver.solve(p, x0) for p, x0 in chunk]
            bar.update(len(chunk))
    else:
        # A worker crash breaks the whole pool: the unfinished chunks get one more pool;
        # chunks that fail in that second pool too are recorded as crashed.
        pending = _run_pool(spec, chunks, list(range(len(chunks))), results, workers, bar)
        if len(pending) == len(chunks):
            raise RuntimeError(
                f"no worker process of {workers} could solve anything (they died at start-up?); "
                "run with workers=1 to see the error"
            )
        if pending:
            pending = _run_pool(spec, chunks, pending, results, workers, bar)
        for i in pending:
            results[i] = [_failed(guesses.shape[1], "crashed: worker process died") for _ in chunks[i]]
            bar.update(len(chunks[i]))
    bar.close()
    return [r for chunk in results for r in chunk]


def _run_dask(spec, chunks, address, bar) -> list[list[SolveResult]]:
    """Run every chunk on a Dask cluster; results come back in chunk order."""
    try:
        from distributed import Client, as_completed
    except ImportError as err:
        raise RuntimeError(
            "a cluster address was given but dask.distributed is not installed (pip install 'trajdiff[cluster]')"
        ) from err
    with Client(address, timeout=60) as client:
        futures = client.map(_solve_chunk_for, [spec] * len(chunks), chunks, pure=False)
        sizes = {f.key: len(c) for f, c in zip(futures, chunks)}
        for fut in as_completed(futures):
            bar.update(sizes[fut.key])
        return client.gather(futures)


def _run_pool(spec, chunks, pending, results, workers, bar) -> list[int]:
    """Run the pending chunks in a fresh pool; returns those lost to a broken pool."""
    ctx = mp.get_context("spawn")
    lost = []
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(spec,))
    try:
        futures = {i: pool.submit(_solve_chunk, chunks[i]) for i in pending}
        for i, fut in futures.items():
            try:
                results[i] = fut.result()
            except BrokenProcessPool:
                lost.append(i)
                continue
            except Exception as exc:  # noqa: BLE001 - recorded, never fatal
                results[i] = [_failed(len(chunks[i][0][1]), f"exception: {exc}") for _ in chunks[i]]
            bar.update(len(chunks[i]))
    except BaseException:  # interrupted (Ctrl-C, SIGTERM): stop the workers now, not after the queue drains
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return lost
