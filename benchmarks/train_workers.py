"""Benchmark: training throughput of one model on N threads against N models at once on 1 thread each.

What `runtime.train_workers` buys. Builds the train stage's Trainer on the workspace's data (`data/<problem>`,
`gt/<problem>`: run generate and gt_violation first) in spawned processes, like the train stage's workers, and
times Trainer.step: first one process with --threads threads, then --threads processes with 1 thread each,
started together. Prints the median step time of each and the throughput ratio (models x steps per second),
measured in one run.

    .venv/bin/python benchmarks/train_workers.py --problem twocar --variant constrained --threads 2 --steps 30
"""

import argparse
import multiprocessing
import time

import numpy as np
import torch

from trajdiff.infra.runtime import load_params, set_threads
from trajdiff.modeling.training import stage_trainer


def median_step(problem_name: str, variant: str, threads: int, steps: int, barrier) -> float:
    """The median Trainer.step time of the train stage's model (seed 0) on `threads` threads."""
    set_threads(threads)
    trainer = stage_trainer(load_params(), problem_name, variant, seed=0)
    x_tr = trainer.data.x_train
    order = torch.randperm(len(x_tr), generator=torch.Generator().manual_seed(1))
    bs, times = trainer.bs, []
    for i in range(3):  # warm-up
        trainer.step(order[(i * bs) % (len(x_tr) - bs) :][:bs])
    barrier.wait()  # every process times its steps at the same time
    for i in range(steps):
        t0 = time.perf_counter()
        trainer.step(order[(i * bs) % (len(x_tr) - bs) :][:bs])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(problem: str, variant: str, procs: int, threads: int, steps: int) -> list[float]:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(procs)
        with ctx.Pool(procs) as pool:
            return pool.starmap(median_step, [(problem, variant, threads, steps, barrier)] * procs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="twocar")
    ap.add_argument("--variant", default="constrained", choices=["vanilla", "constrained"])
    ap.add_argument("--threads", type=int, default=2, help="the threads of the one model, and the model count")
    ap.add_argument("--steps", type=int, default=30, help="timed steps per process (after 3 warm-up steps)")
    args = ap.parse_args()
    (alone,) = run(args.problem, args.variant, 1, args.threads, args.steps)
    together = run(args.problem, args.variant, args.threads, 1, args.steps)
    precision = load_params().train.for_problem(args.problem).precision
    print(f"{args.problem} {args.variant} ({precision}), {args.steps} steps")
    print(f"  1 model on {args.threads} threads:    {alone * 1e3:6.1f} ms per step, {1 / alone:5.1f} steps/s")
    rate = sum(1 / t for t in together)
    per = ", ".join(f"{t * 1e3:.1f}" for t in together)
    print(f"  {args.threads} models on 1 thread each: {per} ms per step, {rate:5.1f} steps/s in all")
    print(f"  throughput ratio: {rate * alone:.2f}x")


if __name__ == "__main__":
    main()
