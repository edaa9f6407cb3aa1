"""How much of the paper term's gradient is signal: V(x~_{k-1}) of the one-step reverse sample, per diffusion step.

For n training rows (x0, y) of the workspace's data (data/<problem>, the train split) and each step t of a grid,
x_t = q_sample(x0, t, eps) and the prediction is the exact target (v or eps of x0 and eps: a perfect denoiser).
Over Z draws of the reverse step's noise z, x~_{t-1} = reverse_step(x_t, t, eps^, z) (losses.one_step_violation,
the training term's own function) and g_z = dV(x~_{t-1}) / d out, the gradient that reaches the network. Per row:

- signal = ||E_z g||, noise = sqrt(E_z ||g - E_z g||^2), snr = signal / noise (medians over rows are printed):
  the term's gradient for one row is one z draw, so snr << 1 means a row's gradient is mostly the noise's;
- ratio = E_z V(x~_{t-1}) / mu_GT(t - 1) (the term's value at a perfect prediction; mu_GT per sample, M draws);
- mean_share = V(x~ with z = 0) / E_z V(x~): how much of V the posterior mean alone carries.

It reads train data only (no val or test). One JSON line per step t; --out appends them to a file.

    .venv/bin/python benchmarks/term_gradient_snr.py --problem twocar --rows 256 --draws 16
"""

import argparse
import json
from pathlib import Path

import torch

from trajdiff.diffusion.losses import ViolationTermOptions, mu_per_sample, one_step_violation
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.runtime import load_params, set_threads
from trajdiff.modeling.models import load_normaliser, split_tensors
from trajdiff.problems import problem_from

STEPS = (1, 2, 5, 10, 20, 50, 100, 200, 350, 499)


def row_stats(schedule, x0, y, t: int, *, violation_fn, clip, draws: int, gen, prediction: str) -> dict:
    """The medians over rows of snr, signal, noise, ratio and mean_share at step t (see the module docstring)."""
    n, D = x0.shape
    tt = torch.full((n,), t, dtype=torch.long)
    eps = torch.randn(n, D, generator=gen, dtype=x0.dtype)
    x_t = schedule.q_sample(x0, tt, eps)
    target = schedule.target(x0, eps, tt, prediction).detach()
    opts = ViolationTermOptions()
    grads, values = [], []
    for _ in range(draws):
        out = target.clone().requires_grad_(True)
        z = torch.randn(n, D, generator=gen, dtype=x0.dtype)
        v = one_step_violation(None, schedule, x_t, tt, y, out, z, violation_fn, opts, prediction, clip)
        (g,) = torch.autograd.grad(v.sum(), out)
        grads.append(g), values.append(v.detach())
    g, v = torch.stack(grads), torch.stack(values)  # [Z, n, D], [Z, n]
    mean_g = g.mean(0)
    signal = mean_g.norm(dim=1)
    noise = (g - mean_g).pow(2).sum(2).mean(0).sqrt()
    with torch.no_grad():
        v0 = one_step_violation(None, schedule, x_t, tt, y, target, torch.zeros_like(x_t), violation_fn, opts,
                                prediction, clip)  # fmt: skip
        mu = mu_per_sample(schedule, x0, (tt - 1).clamp_min(0), torch.randn(n, 8, D, generator=gen, dtype=x0.dtype),
                           y, violation_fn, clip)  # fmt: skip
    ev = v.mean(0)
    med = lambda a: float(torch.median(a))  # noqa: E731
    return dict(
        snr=med(signal / noise.clamp_min(1e-12)), signal=med(signal), noise=med(noise),
        ratio=med(ev / mu.clamp_min(1e-3)), mu_gt=med(mu), v=med(ev), mean_share=med(v0 / ev.clamp_min(1e-12)),
    )  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="twocar")
    ap.add_argument("--rows", type=int, default=256)
    ap.add_argument("--draws", type=int, default=16, help="z draws per row")
    ap.add_argument("--steps", nargs="+", type=int, default=list(STEPS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out")
    args = ap.parse_args()
    set_threads(args.threads)
    params = load_params()
    problem, data = problem_from(params, args.problem), Path("data") / args.problem
    norm = load_normaliser(data, problem)
    x_tr, y_tr = split_tensors(problem, norm, data, "train")
    gen = torch.Generator().manual_seed(args.seed)
    rows = torch.randperm(len(x_tr), generator=gen)[: args.rows]
    x0, y = x_tr[rows].float(), y_tr[rows].float()  # float32, as in training
    schedule = DDPMSchedule(n_steps=params.model.diffusion_steps)
    clip = tuple(torch.as_tensor(b, dtype=torch.float32) for b in norm.unit_bounds(x_tr))
    violation_fn = problem.model_violation(norm)
    for t in args.steps:
        stats = row_stats(schedule, x0, y, t, violation_fn=violation_fn, clip=clip, draws=args.draws, gen=gen,
                          prediction=params.model.prediction)  # fmt: skip
        line = json.dumps({"problem": args.problem, "t": t, **{k: round(v, 5) for k, v in stats.items()}})
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")


if __name__ == "__main__":
    main()
