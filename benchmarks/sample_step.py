"""Benchmark: the sampling pass of the profile's denoiser (one reverse step's network call per row) in fp32 and under
bf16 autocast, interleaved in one run, and what `sampling.precision: auto` picks on this machine.

    .venv/bin/python benchmarks/sample_step.py --rows 2000 --threads 2
"""

import argparse
import functools
import time

import numpy as np
import torch

from trajdiff.diffusion.precision import AutocastModel, resolve_precision
from trajdiff.infra.config import ModelParams, render_profile
from trajdiff.infra.machine import cpu_info, isa_level
from trajdiff.modeling.models import build_model
from trajdiff.problems import get_problem


@torch.no_grad()
def pass_time(model, x, t, y, drop, precision: str, reps: int) -> float:
    """Median seconds of `reps` network calls at `precision` (after one warm-up call)."""
    net, times = AutocastModel(model, precision, "cpu"), []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        net(x, t, y, drop)
        if i:
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--rows", type=int, default=2000, help="rows per pass (the sample stage's batch_size)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    raw = render_profile(args.profile)
    mp = ModelParams(**raw["model"])
    print(f"CPU {cpu_info()['cpu']} ({isa_level()}), {args.threads} threads, {args.rows} rows, {mp.denoiser}")
    print(f"{'problem':10s} {'fp32 ms':>9s} {'bf16 ms':>9s} {'bf16/fp32':>9s}  auto picks")
    for name in raw["problems"]:
        problem = get_problem(name)
        model = build_model(problem, mp).eval()
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(args.rows, problem.x_dim, generator=gen)
        y = torch.rand(args.rows, problem.cond_dim, generator=gen)
        t, drop = torch.full((args.rows,), 10), torch.zeros(args.rows, dtype=torch.bool)
        times = {"fp32": [], "bf16": []}
        for _ in range(3):  # interleaved, so machine load hits both alike
            for precision in times:
                times[precision].append(pass_time(model, x, t, y, drop, precision, args.reps))
        fp32, bf16 = min(times["fp32"]), min(times["bf16"])
        timed = functools.partial(pass_time, model, x, t, y, drop, reps=1)
        auto = resolve_precision("auto", "cpu", step=timed, key=f"bench|sample|{name}|r{args.rows}|t{args.threads}")
        print(f"{name:10s} {fp32 * 1e3:9.1f} {bf16 * 1e3:9.1f} {bf16 / fp32:9.2f}  {auto.precision} ({auto.reason})")


if __name__ == "__main__":
    main()
