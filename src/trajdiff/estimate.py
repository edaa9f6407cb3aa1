"""The pipeline's wall time on this machine, before it runs: a ~10-second calibration scaled by the params' sizes.

Calibration (per problem): three NLP solves from random starts, a vanilla and a constrained train step on random
data at the train batch size and precision, a denoiser pass at the sampling batch, V and its gradient on a batch
of rows, and one stage process's start-up (importing torch, casadi and the library). Each stage's estimate is its
count of these units times their measured cost (docs/benchmarks.md, `make run` prints it before `dvc repro`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from trajdiff.arms import get_arm, present, root
from trajdiff.dataset.generate import random_starts, split_instances
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.precision import AutocastModel, resolve_precision
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.evaluation.time_to_solution import arm_recipe
from trajdiff.infra.config import Params, load_params
from trajdiff.infra.machine import cpu_info, isa_level
from trajdiff.infra.runinfo import process_age_s
from trajdiff.modeling.models import build_model
from trajdiff.modeling.sampler import sampling_precision
from trajdiff.modeling.training import train_workers
from trajdiff.online.instance import instance_engine
from trajdiff.online.projection import CASADI_CHUNK, project
from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec

# A stage process imports more than the estimator (pandas, pyarrow, its step's modules) and records its run for
# MLflow (the import and the store's set-up are the detached flusher's: trajdiff.infra.journal): half again.
STAGE_START_FACTOR = 1.5
WARM_SOLVE_FRACTION = 0.35  # a solve from a model's or a projected start against one from a uniform guess


def median_time(fn, repeats: int = 3) -> float:
    """Median wall seconds of `repeats` calls of fn(), after one warm-up call."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


@dataclass
class Calibration:
    """Measured unit costs of one problem, in seconds."""

    solve_s: float
    train_step_s: dict[str, float] = field(default_factory=dict)  # per trained arm, at the train precision
    forward_per_row_s: float = 0.0  # one denoiser pass, per row, at the sampling batch and precision
    forward_call_s: float = 0.0  # one denoiser pass of one row: the per-step cost a small batch still pays
    v_grad_per_row_s: float = 0.0  # V and its gradient, per row (projection, guidance)
    v_grad_call_s: float = 0.0  # one step of the sample stages' projection on 2 rows (V, gradient, Adam update)
    v_per_row_s: float = 0.0  # V alone, per row (gt_violation)
    instance_step_s: float = 0.0  # one step of the per-instance projection at Table 3's k (the CasADi engine)
    precision: dict[str, str] = field(default_factory=dict)
    kept_per_start: float = 0.75  # the problem's prior (Problem.kept_per_start)


def calibrate(params: Params, name: str, *, threads: int) -> Calibration:
    """Unit costs of problem `name` on this machine (about 2-5 s); the train step on `threads` torch threads (one
    model's), the rest on runtime.threads."""
    problem = get_problem(name, **params.problem[name].model_dump())
    out = Calibration(solve_s=_solve_s(params, problem), kept_per_start=problem.kept_per_start)
    model = build_model(problem, params.model)
    norm = problem.normaliser(problem.tf_filter / 2)
    torch.set_num_threads(threads)
    _time_train_steps(params, problem, model, norm, out, threads=threads)
    torch.set_num_threads(params.runtime.threads)  # the sample stage's threads
    _time_sampling(params, problem, model.eval(), norm, out)
    return out


def _solve_s(params: Params, problem) -> float:
    """Median wall seconds of three NLP solves from uniform random starts."""
    spec = SolverSpec.for_problem(problem, method=params.solver.method, max_iter=params.generate[problem.name].max_iter)
    solver = spec.build()
    inst = split_instances(problem, seed=987_654, n_train=3, n_val=1, n_test=1)
    ids, _, guesses = random_starts(problem, inst.iloc[:3], starts=1, test_starts=1, seed=987_654)
    p_by_id = dict(zip(inst.problem_id, inst.p))
    return statistics.median(solver.solve(p_by_id[i], x0).wall_s for i, x0 in zip(ids, guesses))


def _time_train_steps(params: Params, problem, model, norm, out: Calibration, *, threads: int) -> None:
    """out.train_step_s[variant]: an Adam step of each variant's loss at the train batch and (resolved) precision."""
    name, schedule = problem.name, DDPMSchedule(n_steps=params.model.diffusion_steps)
    tp, bs = params.train.for_problem(name), params.train.batch_size
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(bs, problem.x_dim, generator=gen) * 2 - 1
    y = torch.rand(bs, problem.cond_dim, generator=gen)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    for variant in params.variants:
        term = params.loss_term(variant, name)
        loss = HybridLoss.from_params(
            schedule,
            prediction=params.model.prediction,
            p_uncond=tp.p_uncond,
            term=term,
            violation_fn=problem.model_violation(norm) if term is not None else None,
            mu_curve=torch.ones(params.model.diffusion_steps) if term is not None else None,
        )
        net = AutocastModel(model, "fp32", "cpu")

        def step(precision=None, loss=loss, net=net):
            net.precision = precision or net.precision
            opt.zero_grad(set_to_none=True)
            loss(net, x, y, generator=gen)["loss"].backward()
            opt.step()

        key = f"estimate|train|{name}|{variant}|b{bs}|t{threads}"
        choice = resolve_precision(tp.precision, "cpu", step=step, key=key)
        net.precision = out.precision["train"] = choice.precision
        out.train_step_s[variant] = median_time(step, repeats=2)


def _time_sampling(params: Params, problem, model, norm, out: Calibration) -> None:
    """out's denoiser pass (per row at the sampling batch, and of one row) and V with its gradient (per row, one)."""
    rows = max(1, min(params.sampling.batch_size, 2000))
    xs, ys = torch.rand(rows, problem.x_dim) * 2 - 1, torch.rand(rows, problem.cond_dim)
    t, drop = torch.full((rows,), 10), torch.zeros(rows, dtype=torch.bool)
    # the sample stage's own choice (and cache entry) for this model size and batch
    out.precision["sample"] = sampling_precision(params.sampling, problem, model, rows=rows).precision
    net = AutocastModel(model, out.precision["sample"], "cpu")

    @torch.no_grad()
    def forward(n=rows):
        net(xs[:n], t[:n], ys[:n], drop[:n])

    out.forward_per_row_s = median_time(forward) / rows
    out.forward_call_s = median_time(lambda: forward(n=1))
    vfn = problem.model_violation(norm)

    def v_grad(n=rows):
        z = xs[:n].double().requires_grad_(True)
        torch.autograd.grad(vfn(z, ys[:n].double()).sum(), z)

    out.v_grad_per_row_s = median_time(v_grad) / rows
    # a step of the sample stages' projection on few rows (its tail): project() itself, V, gradient and Adam update
    proj = params.projection.for_problem(problem.name)
    x1, p1 = problem.random_guesses(np.random.default_rng(1), 2), np.repeat(problem.sample_instances(1, 1)[1], 2, 0)
    tail = dict(steps=CASADI_CHUNK, lr=proj.lr, stop_below=-1.0, precision=proj.precision)  # every step taken
    out.v_grad_call_s = median_time(lambda: project(problem, norm, x1, p1, **tail)) / CASADI_CHUNK
    with torch.no_grad():
        out.v_per_row_s = median_time(lambda: vfn(xs.double(), ys.double())) / rows
    tts = params.time_to_solution.get(problem.name)
    k, precision = (tts.k, tts.project_precision) if tts else (4, "fp64")
    x, p = problem.random_guesses(np.random.default_rng(0), k), np.repeat(problem.sample_instances(1, 0)[1], k, 0)
    opts = dict(steps=CASADI_CHUNK, lr=proj.lr, stop_below=-1.0, precision=precision)  # every step taken
    opts["engine"] = instance_engine(precision)
    project(problem, norm, x, p, **opts)  # builds the CasADi step once, as the stage does
    out.instance_step_s = median_time(lambda: project(problem, norm, x, p, **opts)) / CASADI_CHUNK


def startup_s() -> float:
    """Seconds a stage process takes to start: this process's age (it has imported torch, casadi and the
    library; a stage logs to MLflow deferred, without importing it); a subprocess doing the imports where /proc is
    absent."""
    if not os.path.exists("/proc/self/stat"):
        code = "import torch, casadi, pyarrow, pandas, trajdiff.infra.tracking, trajdiff.infra.runtime"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
        return time.perf_counter() - t0
    return process_age_s()


def stage_estimates(
    params: Params,
    cal: dict[str, Calibration],
    start_s: float,
    stages: list[str],
    *,
    dvc_s: float = 3.0,
    cores: int | None = None,
) -> dict:
    """Estimated seconds per stage of `stages` (dvc stage names), from the calibration.

    Args:
        start_s: one Python process's start-up with the stages' libraries (startup_s).  dvc_s: DVC's own cost per
            stage (its start-up and the pipeline's index, as pipeline_stages measures it).  cores: the machine's
            (default: this one's), which sets the models trained at once (runtime.train_workers auto); the
            calibration's unit costs are this machine's.
    Returns:
        {stage: seconds}: dvc_s + STAGE_START_FACTOR x start_s per stage, plus its work, plus start_s more where
        the stage starts worker processes (the solver pools of generate and warmstart, parallel training).
    """
    fixed = stage_startup_s(start_s, dvc_s=dvc_s)
    est = {}
    for stage in stages:
        kind, _, rest = stage.partition("@")
        name = rest.split("-")[0]
        c, g = cal.get(name), params.generate.get(name)
        if c is None or g is None:
            est[stage] = fixed + 2 * start_s  # the report (matplotlib and its figures), stages of other problems
            continue
        n_solves = (g.n_train + g.n_val) * g.starts + g.n_test * g.test_starts
        n_sol = g.n_train * g.starts * c.kept_per_start
        workers = params.solver.workers
        if kind == "generate":
            secs = start_s + n_solves * c.solve_s / workers
        elif kind == "gt_violation":
            secs = params.model.diffusion_steps * params.gt_violation.n_points * params.gt_violation.n_draws
            secs *= c.v_per_row_s
        elif kind == "train":
            tp = params.train.for_problem(name)
            steps = tp.epochs * max(1, int(n_sol // tp.batch_size))
            per_model = [c.train_step_s[v] for v in params.variants]
            rt = params.runtime
            jobs = len(per_model) * len(params.seeds)
            at_once = train_workers(rt.train_workers, rt.model_threads, cores or cpu_info()["cores"], jobs=jobs)
            secs = 1.1 * steps * sum(per_model) * len(params.seeds) / at_once + (start_s if at_once > 1 else 0.0)
            secs += len(per_model) * len(params.seeds) * 2.0  # each model's MLflow run, artifacts and plot
        elif kind in ("sample", "sample_uniform"):
            secs = _sample_s(params, name, c, uniform=kind == "sample_uniform", stage=stage)
        elif kind == "warmstart":
            w = params.warmstart[name]
            arms = [a for a in present(params.variants) if w.arms is None or a in w.arms]  # the stage's arms
            per = sum(1.0 if a == "uniform" else WARM_SOLVE_FRACTION for a in arms)
            secs = start_s + w.n_problems * w.n_samples * len(params.seeds) * per * c.solve_s / workers
        elif kind == "time_to_solution":
            secs = start_s + _time_to_solution_s(params, name, c)
        else:  # register, evaluate: MLflow logging and bootstraps
            secs = 2.0 + (params.evaluate.bootstrap * 2e-3 if kind == "evaluate" else 0.0)
        est[stage] = fixed + secs
    return est


def _sample_s(params: Params, name: str, c: Calibration, *, uniform: bool, stage: str) -> float:
    """A sample stage: its splits' rows through the reverse process (and guidance), then their projections."""
    sp, cfg = params.sample_sizes[name], params.sampling
    splits = [s for s in ("val", "test") if s in stage.split("-")] or ["val", "test"]
    rows = sum(sp.for_split(s)[0] * sp.for_split(s)[1] for s in splits)
    proj = params.projection.for_problem(name)
    project = proj.steps * c.v_grad_call_s  # each projection's tail runs all its steps, however few rows remain
    if uniform:
        return project + rows * len(params.seeds) * 0.5 * proj.steps * c.v_grad_per_row_s
    steps = cfg.ddim_steps if cfg.sampler == "ddim" else params.model.diffusion_steps
    passes = steps * (2 if cfg.guidance[name] > 0 else 1)
    guided = cfg.violation_guidance[name].last_steps if name in cfg.violation_guidance else 0
    batches = -(-rows // cfg.batch_size)
    reverse = rows * (passes * c.forward_per_row_s + guided * (c.forward_per_row_s + c.v_grad_per_row_s))
    reverse += batches * (passes + guided) * c.forward_call_s + guided * c.v_grad_call_s
    # the raw and the guided arm are projected, ~15 % of their row-steps active
    return reverse + 2 * project + rows * 2 * 0.15 * proj.steps * c.v_grad_per_row_s


def _time_to_solution_s(params: Params, name: str, c: Calibration) -> float:
    """Table 3: per test instance, each arm's run (one per model seed for a trained arm): its candidates drawn for
    the instance alone and refined as time_to_solution.arm_recipe says, then its solves on the solver workers, all
    k of them waited for."""
    tts = params.time_to_solution.get(name)
    if tts is None:
        return 0.0
    per_instance = 0.0
    for arm in tts.arms or present(params.variants):
        sampling, projection = arm_recipe(params, name, arm)
        rule, trained = tts.rank.get(arm), get_arm(root(arm)).trained
        draw, solves = (rule.draw, rule.solve) if rule else (tts.k, tts.k)
        t = -(-solves // params.solver.workers) * c.solve_s * (1.0 if arm == "uniform" else WARM_SOLVE_FRACTION)
        if trained:
            steps = params.model.diffusion_steps if sampling.sampler == "ddpm" else sampling.ddim_steps
            passes = steps * (2 if sampling.guidance > 0 else 1)  # CFG: a conditional and an unconditional pass
            t += passes * (c.forward_call_s + draw * c.forward_per_row_s)
        t += projection.steps * c.instance_step_s
        per_instance += t * (len(params.seeds) if trained else 1)
    return tts.n_problems * per_instance


def pipeline_stages() -> tuple[list[str], float]:
    """The names of dvc.yaml's stages (foreach/matrix expanded), in DVC's order, and the seconds DVC took to import
    and index the pipeline (what every `dvc repro` stage costs again)."""
    t0 = time.perf_counter()
    from dvc.repo import Repo

    with Repo(".") as repo:
        return [s.addressing for s in repo.index.stages], time.perf_counter() - t0


def stage_startup_s(start_s: float, *, dvc_s: float = 3.0) -> float:
    """A stage's start-up as its log splits it (trajdiff.infra.tracking.stage_run: process start to its work):
    DVC's own per-stage cost and STAGE_START_FACTOR x one process's start-up; the rest of its estimate is work."""
    return dvc_s + STAGE_START_FACTOR * start_s


def render(profile: str, est: dict[str, float], precision: dict[str, dict], calibration_s: float, *, startup_s=0.0):
    """What `make run` prints first: the machine, the precision per problem, the estimate per stage kind (its
    start-up and work apart: startup_s per stage, stage_startup_s)."""
    info = cpu_info()
    lines = [f"machine: {info['cpu']}, {info['cores']} cores, {isa_level()} (native bf16: {info['native_bf16']})"]
    if torch.cuda.is_available():
        lines.append("  (a CUDA device is present: the estimate below is calibrated on the CPU)")
    chosen = "; ".join(f"{name}: train {p['train']}, sampling {p['sample']}" for name, p in precision.items())
    lines.append(f"precision {chosen} (auto: bf16 only where native and measured faster)")
    kinds: dict[str, list[float]] = {}
    for stage, secs in est.items():
        kind = kinds.setdefault(stage.split("@")[0], [0, 0.0])
        kind[0], kind[1] = kind[0] + 1, kind[1] + secs
    kinds["total"] = [len(est), sum(est.values())]
    lines.append(f"estimated wall time, profile {profile} (calibrated in {calibration_s:.0f} s):")
    lines.append(f"  {'stage':<16s} {'stages':>6s} {'total':>9s} {'start-up':>9s} {'work':>9s}")
    for kind, (n, secs) in kinds.items():
        up = min(secs, n * startup_s)
        row = " ".join(f"{v / 60:5.1f} min" for v in (secs, up, secs - up))
        lines.append(f"  {kind:<16s} {n:6d} {row}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--json", help="also write {stage: seconds} here")
    ap.add_argument("--cores", type=int, help="the run's time on a machine with this many cores (default: this one's)")
    args = ap.parse_args(argv)
    start = startup_s()  # first: the process's age is its start-up
    t0 = time.perf_counter()
    params = load_params(args.params)
    threads = params.runtime.model_threads
    cal = {name: calibrate(params, name, threads=threads) for name in params.problems}
    stages, dvc_s = pipeline_stages()
    est = stage_estimates(params, cal, start, stages, dvc_s=dvc_s, cores=args.cores)
    precision = {name: c.precision for name, c in cal.items()}
    up = stage_startup_s(start, dvc_s=dvc_s)
    print(render(params.profile, est, precision, time.perf_counter() - t0, startup_s=up))  # the command's result
    if args.json:
        record = {"stages": est, "precision": precision, "start_s": start, "dvc_s": dvc_s, "stage_startup_s": up}
        with open(args.json, "w") as f:
            json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
