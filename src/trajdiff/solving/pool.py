"""A persistent pool of solver processes, built once, that times each solve's end from a caller's clock."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

import numpy as np

from trajdiff.problems import SolveResult
from trajdiff.solving.parallel import SolverSpec, failed_result, init_worker, solve_chunk


def _ready(delay_s: float) -> int:
    """A warm-up task: this worker's pid, after delay_s (so that every worker of the pool takes one)."""
    time.sleep(delay_s)
    return os.getpid()


class SolverPool:
    """Solver processes built once beforehand (solve.init_worker: one solver per spec), reused for every instance.

    A context manager: `with SolverPool(specs, workers=2) as pool: pool.solve(tasks, t0)`. With workers == 1 the
    solves run in this process, one after another (the solvers are built here, once); with more, each task goes to
    an idle worker process as soon as one is free, and the results come back in finishing order.

    Args:
        specs: the solver specs the tasks will use (each worker builds every one at start-up; a spec not listed is
            built at its first task); workers: solver processes (1: in this process); warm_up: start every worker
            process and build the solvers now (else at the first tasks, as a plain ProcessPoolExecutor does; with
            workers == 1, each solver at its first task).
    """

    def __init__(self, specs: Sequence[SolverSpec], *, workers: int = 1, warm_up: bool = True):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.specs, self.workers = tuple(dict.fromkeys(specs)), workers
        self._solvers: dict = {}
        self._pool: ProcessPoolExecutor | None = None
        if workers == 1:
            self._solvers = {s: s.build() for s in self.specs} if warm_up else {}
            return
        self._pool = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=init_worker, initargs=(self.specs,)
        )
        if warm_up:
            self._warm_up()

    def _warm_up(self, *, rounds: int = 50) -> None:
        """Start every worker process (and build its solvers) now, not at the first instance."""
        seen: set[int] = set()
        for _ in range(rounds):
            seen |= {f.result() for f in [self._pool.submit(_ready, 0.05) for _ in range(self.workers)]}
            if len(seen) >= self.workers:
                return
        raise RuntimeError(f"only {len(seen)} of {self.workers} solver processes started")

    def solve(
        self, tasks: Sequence[tuple[SolverSpec, np.ndarray, np.ndarray]], t0: float
    ) -> list[tuple[float, int, SolveResult]]:
        """Solve every task (spec, p [P], x0 [D]); each one's end time is taken when its result is back here.

        Args:
            tasks: (solver spec, the instance's physical parameters [P], the start x0 [D]) each;
            t0: the caller's clock start (time.perf_counter()).
        Returns:
            [(seconds from t0 to the solve's end, the task's index, its SolveResult)] in finishing order. A task
            whose worker raised is a failed SolveResult whose status says why; it never stops the others.
        """
        out: list[tuple[float, int, SolveResult]] = []
        if self._pool is None:
            for i, (spec, p, x0) in enumerate(tasks):
                if spec not in self._solvers:
                    self._solvers[spec] = spec.build()
                r = self._solvers[spec].solve(p, x0)
                out.append((time.perf_counter() - t0, i, r))
            return out
        futures = {self._pool.submit(solve_chunk, [task]): i for i, task in enumerate(tasks)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            now = time.perf_counter() - t0
            for f in sorted(done, key=futures.get):
                i = futures[f]
                try:
                    r = f.result()[0]
                except Exception as exc:  # noqa: BLE001 - recorded, never fatal
                    r = failed_result(len(tasks[i][2]), f"exception: {exc}")
                out.append((now, i, r))
        return out

    def close(self) -> None:
        """Stop the worker processes (a no-op in-process)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> SolverPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
