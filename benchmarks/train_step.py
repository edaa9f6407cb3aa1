"""Benchmark: constrained vs vanilla training step time per problem, measured in one run, with fp32 against bf16
autocast and what `precision: auto` picks on this machine (diffusion.precision.resolve_precision)."""

import argparse
import functools
import time

import numpy as np
import torch

from trajdiff.diffusion.losses import hybrid_loss
from trajdiff.diffusion.precision import AutocastModel, resolve_precision
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.config import ModelParams, render_profile
from trajdiff.infra.machine import isa_level
from trajdiff.modeling.models import build_model
from trajdiff.problems import get_problem


def step_time(model, schedule, opt, x, y, *, violation_fn, mu, prediction, reps: int) -> float:
    gen = torch.Generator().manual_seed(0)
    times = []
    for i in range(reps + 2):
        t0 = time.perf_counter()
        out = hybrid_loss(
            model, schedule, x, y, generator=gen, prediction=prediction, violation_fn=violation_fn, mu_curve=mu, lam=0.1
        )
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        if i >= 2:  # warm-up
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def step_at(precision: str, *, model, schedule, opt, x, y, violation_fn, mu, prediction) -> float:
    """One timed step (after step_time's warm-up) under autocast at `precision`."""
    model = AutocastModel(model, precision, "cpu")
    return step_time(model, schedule, opt, x, y, violation_fn=violation_fn, mu=mu, prediction=prediction, reps=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--precision",
        default="bf16",
        choices=["bf16", "none"],
        help="also time the constrained step at this autocast precision (none: skip)",
    )
    ap.add_argument("--batches", nargs="+", type=int, default=[256, 1024], help="batch sizes to time")
    ap.add_argument("--denoiser", choices=["mlp", "unet"], help="override the profile's denoiser")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    raw = render_profile(args.profile)["model"]
    mp = ModelParams(**{**raw, **({"denoiser": args.denoiser} if args.denoiser else {})})
    size = f"width {mp.mlp_width} x {mp.mlp_blocks}" if mp.denoiser == "mlp" else mp.base_width
    print(f"model: {mp.denoiser} ({size}), prediction {mp.prediction}, {args.threads} threads, CPU {isa_level()}")
    amp = args.precision != "none"
    print(
        f"{'problem':10s} {'batch':>6s} {'vanilla ms':>11s} {'constr. ms':>11s} {'ratio':>6s}"
        + (f" {args.precision + ' c. ms':>11s} {'vs fp32':>7s}" if amp else "")
        + "  auto picks"
    )
    for name in ("tabletop", "twocar"):
        problem = get_problem(name)
        norm = problem.normaliser()
        model = build_model(problem, mp)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        schedule = DDPMSchedule(n_steps=mp.diffusion_steps)
        mu = torch.full((mp.diffusion_steps,), 1.0)
        _, p = problem.sample_instances(1024, 0)
        for batch in args.batches:
            x = torch.rand(batch, problem.x_dim) * 2 - 1
            y = torch.as_tensor(norm.y_to_unit(problem.condition_features(p[:batch])), dtype=torch.float32)
            # interleave the two so machine load hits both alike
            tv, tc, ta = [], [], []
            for _ in range(3):
                tv.append(
                    step_time(
                        model,
                        schedule,
                        opt,
                        x,
                        y,
                        violation_fn=None,
                        mu=None,
                        prediction=mp.prediction,
                        reps=args.reps // 3,
                    )
                )
                tc.append(
                    step_time(
                        model,
                        schedule,
                        opt,
                        x,
                        y,
                        violation_fn=problem.model_violation(norm),
                        mu=mu,
                        prediction=mp.prediction,
                        reps=args.reps // 3,
                    )
                )
                if amp:
                    ta.append(
                        step_time(
                            AutocastModel(model, args.precision, "cpu"),
                            schedule,
                            opt,
                            x,
                            y,
                            violation_fn=problem.model_violation(norm),
                            mu=mu,
                            prediction=mp.prediction,
                            reps=args.reps // 3,
                        )
                    )
            v, c = min(tv), min(tc)
            timed = functools.partial(  # the constrained step at one precision
                step_at,
                model=model,
                schedule=schedule,
                opt=opt,
                x=x,
                y=y,
                violation_fn=problem.model_violation(norm),
                mu=mu,
                prediction=mp.prediction,
            )
            auto = resolve_precision("auto", "cpu", step=timed, key=f"bench|train|{name}|b{batch}|t{args.threads}")
            print(
                f"{name:10s} {batch:6d} {v * 1e3:11.1f} {c * 1e3:11.1f} {c / v:6.2f}"
                + (f" {min(ta) * 1e3:11.1f} {min(ta) / c:7.2f}" if amp else "")
                + f"  {auto.precision} ({auto.reason})"
            )


if __name__ == "__main__":
    main()
