"""Expected wall time of the `paper` profile: FLOPs counted on the real models, solves from measured rates.

Training and sampling: torch's FlopCounterMode counts the FLOPs of one training step (forward + backward, the
constrained loss included) and one guided sampling step (a forward of 2B rows) of the paper's U-Net at the
paper profile's batch; the GPU time is FLOPs / (peak x utilisation), with the peak and the utilisation given
on the command line (their defaults are assumptions, not measurements: say so when quoting them). A CPU step is
also timed here, so the FLOP count can be checked against a real clock on this machine.

Solves (generate and warmstart): the count follows from the profile; the time uses a per-worker solve rate
(default: the one measured by benchmarks/solve_speed.py on this machine) and the worker count N.

    .venv/bin/python benchmarks/paper_estimate.py --workers 16 64 --peak-tflops 989 --utilisation 0.2
"""

import argparse
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from trajdiff.diffusion.losses import hybrid_loss
from trajdiff.diffusion.sampling import guided_output
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.config import ModelParams, render_profile
from trajdiff.modeling.models import build_model
from trajdiff.problems import get_problem

PAPER_SOLUTIONS = {"tabletop": 237_000, "twocar": 114_000}  # locally optimal solutions in the paper's data sets


def flops(fn) -> float:
    with FlopCounterMode(display=False) as fc:
        fn()
    return float(fc.get_total_flops())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", nargs="+", type=int, default=[16, 64])
    ap.add_argument("--peak-tflops", type=float, default=989.0, help="dense bf16 peak (H100 SXM: 989; assumed)")
    ap.add_argument("--utilisation", type=float, default=0.2, help="achieved share of peak (assumed)")
    ap.add_argument(
        "--solve-rate",
        nargs=2,
        type=float,
        default=[20.7, 11.8],
        metavar=("TABLETOP", "TWOCAR"),
        help="solves/s per worker (measured: benchmarks/solve_speed.py, 1 worker)",
    )
    ap.add_argument("--cpu-batch", type=int, default=16, help="batch of the CPU timing check")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    prof = render_profile("paper")
    mp, tp, seeds = ModelParams(**prof["model"]), prof["train"], prof["seeds"]
    rate = dict(zip(("tabletop", "twocar"), args.solve_rate))
    gpu = args.peak_tflops * 1e12 * args.utilisation
    print(
        f"paper profile: {mp.denoiser} base {mp.base_width} x {tuple(mp.mults)}, batch {tp['batch_size']}, "
        f"{tp['epochs']} epochs, {len(seeds)} seeds; "
        f"GPU at {args.peak_tflops:g} TFLOP/s x {args.utilisation:g} (assumed)"
    )
    total_gpu = 0.0
    for name in prof["problems"]:
        problem, g = get_problem(name, **prof["problem"][name]), prof["generate"][name]
        model, schedule = build_model(problem, mp), DDPMSchedule(n_steps=mp.diffusion_steps)
        mu, vio = torch.ones(mp.diffusion_steps), problem.model_violation(problem.normaliser())

        def step(b):
            x, y = torch.rand(b, problem.x_dim) * 2 - 1, torch.rand(b, problem.cond_dim)
            out = hybrid_loss(
                model,
                schedule,
                x,
                y,
                generator=torch.Generator().manual_seed(0),
                prediction=mp.prediction,
                violation_fn=vio,
                mu_curve=mu,
            )
            out["loss"].backward()

        def sample_step(b):
            x, y = torch.rand(b, problem.x_dim), torch.rand(b, problem.cond_dim)
            with torch.no_grad():
                guided_output(model, x, torch.zeros(b, dtype=torch.long), y, guidance=4.0)

        # FLOPs are linear in the batch: count at the small CPU batch and scale (the paper's batch would take
        # minutes on a CPU); the same step is timed to give this machine's achieved rate
        b, cb = tp["batch_size"], args.cpu_batch
        f_small = flops(lambda: step(cb))
        f_train, f_sample = f_small * b / cb, flops(lambda: sample_step(cb)) / cb
        t0 = time.perf_counter()
        step(cb)
        cpu_rate = f_small / (time.perf_counter() - t0)
        # training set size: the paper's (spec §2); deduplicated optima are fewer, so this is an upper bound
        n_solutions = PAPER_SOLUTIONS[name]
        steps = tp["epochs"] * int(n_solutions // b)
        train_s = steps * f_train / gpu
        sp = prof["sample_sizes"][name]
        n_samples = sp["n_test_problems"] * sp["n_samples"] + sp["n_val_problems"] * sp["n_val_samples"]  # test + val
        sample_s = n_samples * mp.diffusion_steps * f_sample / gpu
        solves = (g["n_train"] + g["n_val"]) * g["starts"] + g["n_test"] * g["test_starts"]
        warm = prof["warmstart"][name]["n_problems"] * prof["warmstart"][name]["n_samples"] * len(seeds) * 3
        total_gpu += 2 * len(seeds) * (train_s + sample_s)
        print(
            f"\n{name}: {sum(p.numel() for p in model.parameters()) / 1e6:.1f} M params; "
            f"train step {f_train / 1e12:.2f} TFLOP (batch {b}), sampling {f_sample / 1e9:.2f} GFLOP per sample-step; "
            f"CPU check: {cpu_rate / 1e9:.1f} GFLOP/s at batch {args.cpu_batch}"
        )
        print(
            f"  train: ~{n_solutions:.0f} solutions -> {steps} steps -> {train_s / 3600:.2f} GPU h per model "
            f"({2 * len(seeds)} models: {2 * len(seeds) * train_s / 3600:.1f} h)"
        )
        print(f"  sample: {n_samples} samples x {mp.diffusion_steps} steps -> {sample_s / 60:.1f} GPU min per model")
        for n in args.workers:
            print(
                f"  solves on {n} workers: generate {solves} -> {solves / (rate[name] * n) / 60:.1f} min, "
                f"warmstart {warm} -> {warm / (rate[name] * n) / 60:.1f} min"
            )
    print(f"\nGPU total (train + sample, all models): {total_gpu / 3600:.1f} h")


if __name__ == "__main__":
    main()
