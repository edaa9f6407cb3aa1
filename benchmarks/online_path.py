"""Benchmark: the per-instance path's parts at Table 3's k, in one run: the candidates (draw_candidates: the CFG
DDIM passes of the profile's denoiser), one denoiser pass of those rows alone, and the projection's cost per Adam
step at a batch of k: torch's fp32 (the batch path's arithmetic) and the CasADi engine's fp64 (the per-instance
path's, `project(..., engine="casadi")`), beside V and its gradient from the problem's CasADi function alone (the
NLP's own V, `Problem.casadi_violation`).

The denoiser has the profile's size and random weights: its time does not depend on the weights. The projection
runs every step (no stop rule), so its time per step is the cost a feasible-at-once candidate never pays.

    .venv/bin/python benchmarks/online_path.py --profile default --k 4 --threads 1
"""

from __future__ import annotations

import argparse

import casadi as ca
import numpy as np
import torch

from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.estimate import median_time
from trajdiff.infra.config import render_profile, validate
from trajdiff.infra.machine import cpu_info, isa_level
from trajdiff.modeling.models import build_model
from trajdiff.online.instance import LoadedModel, OnlineSampling, draw_candidates
from trajdiff.online.projection import project
from trajdiff.problems import get_problem


def median_ms(fn, repeats: int) -> float:
    return 1e3 * median_time(fn, repeats)


def casadi_v_grad(problem, k: int):
    """V and its gradient in x for k instances at once, from the problem's CasADi V (expanded to SX, mapped)."""
    x, p = ca.SX.sym("x", problem.x_dim), ca.SX.sym("p", problem.param_dim)
    v = problem.casadi_violation().expand()(x, p)[0]
    return ca.Function("v_grad", [x, p], [v, ca.gradient(v, x)]).map(k)


def problem_row(params, name: str, *, k: int, repeats: int) -> str:
    """One problem's row: candidates, one pass, projection per step, CasADi V + gradient (ms medians)."""
    problem = get_problem(name, **params.problem[name].model_dump())
    model = build_model(problem, params.model).eval()
    norm = problem.normaliser(problem.tf_filter / 2)
    schedule = DDPMSchedule(n_steps=params.model.diffusion_steps)
    loaded = LoadedModel(model, schedule, norm, {"model": params.model.model_dump()})
    tts = params.time_to_solution[name]
    sampler, steps = tts.sampler or params.sampling.sampler, tts.steps or params.sampling.ddim_steps
    sampling = OnlineSampling(guidance=params.sampling.guidance[name], sampler=sampler, ddim_steps=steps)
    _, ps = problem.sample_instances(k, 12_345)
    seeds = iter(range(10**6))
    cand = median_ms(lambda: draw_candidates(problem, ps[0], loaded, k, next(seeds), sampling), repeats)
    x0, _, _ = draw_candidates(problem, ps[0], loaded, k, 0, sampling)
    rows = 2 * k  # the CFG pair in one batch
    xt, t = torch.randn(rows, problem.x_dim), torch.zeros(rows, dtype=torch.long)
    y, drop = torch.rand(rows, problem.cond_dim), torch.zeros(rows, dtype=torch.bool)
    with torch.inference_mode():
        one_pass = median_ms(lambda: model(xt, t, y, drop), repeats)
    p = np.repeat(ps[:1], k, 0)
    lr = params.projection.lr
    step = median_ms(lambda: project(problem, norm, x0, p, steps=20, lr=lr, stop_below=-1.0, precision="fp32"), 5) / 20
    cas_kw = dict(steps=200, lr=lr, stop_below=-1.0, precision="fp64", engine="casadi")
    project(problem, norm, x0, p, **cas_kw)  # builds (and caches) the CasADi step function
    cas_step = median_ms(lambda: project(problem, norm, x0, p, **cas_kw), 5) / 200
    f = casadi_v_grad(problem, k)
    cas = median_ms(lambda: [np.asarray(out) for out in f(x0.T, p.T)], repeats)
    return f"| {name} | {cand:.2f} ({sampler}, {steps}) | {one_pass:.2f} | {step:.3f} | {cas_step:.3f} | {cas:.3f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--k", type=int, default=4, help="candidates per instance (Table 3's time_to_solution.<P>.k)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = validate(render_profile(args.profile))
    info = cpu_info()
    print(f"# {info['cpu']}, {info['cores']} cores, {isa_level()}, {args.threads} thread(s); k = {args.k}, ms medians")
    print(
        "| problem | candidates (sampler, steps) | one pass, 2k rows | projection per Adam step, torch fp32 | "
        "the same, CasADi fp64 | CasADi V, grad |"
    )
    print("|---|---|---|---|---|---|")
    for name in params.problems:
        print(problem_row(params, name, k=args.k, repeats=args.repeats))


if __name__ == "__main__":
    main()
