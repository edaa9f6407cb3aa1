"""Benchmark: the Trainer's whole step (loss, backward, clip, Adam, EMA) with Adam's three implementations.

Builds the train stage's Trainer on the workspace's data (`data/<problem>`, `gt/<problem>`: run generate and
gt_violation first) and times Trainer.step with torch.optim.Adam as a per-tensor loop (`foreach=False`, what the
Trainer gets on a CPU), with `foreach=True` and with `fused=True`, interleaved so machine load hits all alike.
Prints the median step time of each, its ratio to the loop's, measured in one run, and whether its weights after
the timed steps are bit-identical to the loop's (a change of implementation that is not needs a retrain).

    .venv/bin/python benchmarks/optimizer_step.py --problem twocar --variant constrained --steps 40 --threads 2
"""

import argparse
import time

import numpy as np
import torch

from trajdiff.diffusion.trainer import Trainer
from trajdiff.infra.runtime import load_params, set_threads
from trajdiff.modeling.training import stage_trainer

IMPLEMENTATIONS = {"loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def make_trainer(params, name: str, variant: str, adam: dict) -> Trainer:
    """The train stage's Trainer for (name, variant, seed 0), with torch.optim.Adam(**adam)."""
    trainer = stage_trainer(params, name, variant, seed=0)
    trainer.opt = torch.optim.Adam(trainer.model.parameters(), lr=trainer.p.lr, **adam)
    return trainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="twocar")
    ap.add_argument("--variant", default="constrained", choices=["vanilla", "constrained"])
    ap.add_argument("--steps", type=int, default=40, help="timed steps per implementation (after 3 warm-up steps)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    set_threads(args.threads)
    params = load_params()
    trainers = {k: make_trainer(params, args.problem, args.variant, kw) for k, kw in IMPLEMENTATIONS.items()}
    n, bs = len(trainers["loop"].data.x_train), trainers["loop"].bs
    order = torch.randperm(n, generator=torch.Generator().manual_seed(1))
    times = {k: [] for k in trainers}
    for i in range(args.steps + 3):
        idx = order[(i * bs) % (n - bs) :][:bs]
        for k, tr in trainers.items():  # interleaved: each step of each implementation in turn
            t0 = time.perf_counter()
            tr.step(idx)
            if i >= 3:
                times[k].append(time.perf_counter() - t0)
    ref = trainers["loop"].model.state_dict()
    base = float(np.median(times["loop"]))
    print(f"{args.problem} {args.variant}, batch {bs}, {args.threads} threads, {args.steps} steps")
    for k, tr in trainers.items():
        med = float(np.median(times[k]))
        same = all(torch.equal(v, ref[name]) for name, v in tr.model.state_dict().items())
        print(f"  Adam {k:8s} {med * 1e3:7.1f} ms per step  {med / base:5.2f}x the loop  weights bit-identical: {same}")


if __name__ == "__main__":
    main()
