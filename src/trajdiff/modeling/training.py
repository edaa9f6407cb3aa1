"""The train step: every (trained arm, seed) denoiser of one problem, each trained alone in a worker process."""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from trajdiff.arms import get_arm
from trajdiff.diffusion.checkpoint import discard_stale_checkpoint
from trajdiff.diffusion.diagnostics import diag_columns, draw_diagnostics
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.precision import PrecisionChoice, resolve_precision
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.trainer import TrainData, Trainer
from trajdiff.infra.io import InputError, new_figure, save_figure, write_bytes_atomic, write_json, write_torch
from trajdiff.infra.logs import setup_logging
from trajdiff.infra.runtime import device, set_threads
from trajdiff.modeling.models import build_model, load_mu_curve, load_normaliser, split_tensors, training_resume_key
from trajdiff.problems import problem_from

logger = logging.getLogger(__name__)
CURVE_COLUMNS = ("step", "loss", "l_diff", "l_vio", "ratio_mean", "floor_frac", "x0_ratio_mean", "grad_norm")
# the validation losses every train.val_every epochs, of the raw and the EMA weights: what epochs are chosen against
VAL_COLUMNS = ("epoch", "step") + tuple(f"{w}_{k}" for w in ("raw", "ema") for k in ("loss", "l_diff", "l_vio"))
DIAG_EVERY = 100  # steps between the violation term's diagnostic rows (train.diag_every, when params have it)


@dataclass(frozen=True)
class TrainJob:
    """One model: problem, trained arm (params.variants) and seed; `threads` torch threads train it."""

    problem: str
    variant: str
    seed: int
    threads: int
    precision: str = ""  # the resolved train precision (train_precision); "" = resolve params' value here

    @property
    def name(self) -> str:
        return f"{self.variant}-{self.seed}"

    def paths(self) -> dict[str, Path]:
        """model (models/P/V-S.pt), checkpoint, metrics (.json), curve (.csv), validation curve (V-S_val.csv) and plot
        (.png) of this model, and (written for every model with a violation term) its diagnostics' table
        (V-S_diag.csv) and figure (_diag.png)."""
        metrics, plots = Path("metrics/train") / self.problem, Path("plots/train") / self.problem
        return {
            "model": Path("models") / self.problem / f"{self.name}.pt",
            "checkpoint": Path("checkpoints") / self.problem / f"{self.name}.pt",
            "metrics": metrics / f"{self.name}.json",
            "curve": metrics / f"{self.name}.csv",
            "val_curve": metrics / f"{self.name}_val.csv",
            "plot": plots / f"{self.name}.png",
            "diag": metrics / f"{self.name}_diag.csv",
            "diag_plot": plots / f"{self.name}_diag.png",
        }


def build_loss(problem, norm, schedule, x_train, *, prediction: str, p_uncond: float, term, gt_dir: Path):
    """HybridLoss as the train stage builds it (benchmarks and probes call it too): the arm's constraint term
    (config.ViolationTermParams, None: vanilla), V in the model's box, mu_GT's curve from gt_dir, one-step samples
    clipped to the box of the training data x_train."""
    return HybridLoss.from_params(
        schedule,
        prediction=prediction,
        p_uncond=p_uncond,
        term=term,
        violation_fn=problem.model_violation(norm) if term is not None else None,
        mu_curve=load_mu_curve(gt_dir) if term is not None else None,
        clip=norm.unit_bounds(x_train),
    )


def load_training_data(params, problem_name: str, variant: str | None = None):
    """(problem, normaliser, TrainData) of the train stage: data/<problem>'s train and val solutions, normalised;
    for an arm with near_best (arms.Arm), only the solutions near their instance's best objective, in both splits."""
    problem, data = problem_from(params, problem_name), Path("data") / problem_name
    norm = load_normaliser(data, problem)
    near_best = get_arm(variant).near_best if variant is not None else None
    x_tr, y_tr = split_tensors(problem, norm, data, "train", near_best=near_best)
    x_va, y_va = split_tensors(problem, norm, data, "val", near_best=near_best)
    return problem, norm, TrainData(x_tr, y_tr, x_va, y_va)


def build_trainer(problem, norm, data: TrainData, *, model_params, train_params, term, seed: int, gt_dir: Path, **opts):
    """The train stage's denoiser (weights initialised from `seed`), HybridLoss and Trainer.

    Args:
        model_params, train_params: config.ModelParams and the problem's TrainParams.  term: the arm's
            ViolationTermParams (None: vanilla).  gt_dir: where mu_GT's curve is.  opts: more Trainer keywords
            (device, checkpoint_path, extra_state).
    """
    torch.manual_seed(seed)  # weight initialisation
    model = build_model(problem, model_params)
    schedule = DDPMSchedule(n_steps=model_params.diffusion_steps)
    loss = build_loss(
        problem,
        norm,
        schedule,
        data.x_train,
        prediction=model_params.prediction,
        p_uncond=train_params.p_uncond,
        term=term,
        gt_dir=gt_dir,
    )
    return Trainer(model, schedule, loss, data, train_params, seed=seed, **opts)


def stage_trainer(params, problem_name: str, variant: str, *, seed: int = 0, precision: str = "") -> Trainer:
    """The Trainer the train stage builds for (problem, variant, seed), without a checkpoint (benchmarks).

    precision: the autocast precision (default: train.precision, auto resolved by train_precision on 1 thread).
    """
    problem, norm, data = load_training_data(params, problem_name, variant)
    tp = params.train.for_problem(problem_name)
    if precision or tp.precision == "auto":
        precision = precision or train_precision(params, problem_name, threads=torch.get_num_threads()).precision
        tp = tp.model_copy(update={"precision": precision})
    return build_trainer(
        problem,
        norm,
        data,
        model_params=params.model,
        train_params=tp,
        term=params.loss_term(variant, problem_name),
        seed=seed,
        gt_dir=Path("gt") / problem_name,
    )


def train_precision(params, problem_name: str, threads: int) -> PrecisionChoice:
    """train.precision of one problem resolved on this machine (diffusion.precision.resolve_precision).

    For auto on a CPU with native bf16, the timed step is a real Trainer step of the problem's costliest arm (the
    last with a constraint term, else the first) at the train batch size, on `threads` torch threads.
    """
    tp, dev = params.train.for_problem(problem_name), device(params)
    termed = [v for v in params.variants if params.loss_term(v) is not None]
    variant = (termed or list(params.variants))[-1]
    trainer = []

    def step(precision: str) -> None:
        if not trainer:
            set_threads(threads)
            trainer.append(stage_trainer(params, problem_name, variant, precision="fp32"))
        t = trainer[0]
        t.net.precision = precision
        t.step(torch.arange(t.bs))

    m = params.model
    size = f"{m.denoiser}:{m.mlp_width}x{m.mlp_blocks}:{m.base_width}"
    key = f"train|{problem_name}|{variant}|{size}|b{tp.batch_size}|t{threads}"
    return resolve_precision(tp.precision, dev, step=step, key=key)


def train_model(params, job: TrainJob, *, progress: bool = True, report=None) -> dict:
    """Train one model (resuming its checkpoint of exactly these params, data and code) and write its files.

    The checkpoint of a finished model is kept (checkpoints/, not a DVC output): the problem's train stage reruns
    when any arm's params change, and a model whose own params, data and code did not change is then written
    again from it, bit for bit, without training.

    Runs in a worker process (or in the caller's when there is one worker): torch gets job.threads threads, so
    the weights depend on the thread count, never on how many models train at once.
    Args:
        progress: a tqdm bar of the steps (off in worker processes).
        report: None, or report(name, step, total) at the start, every log_every steps and at the end.
    Returns:
        {"metrics", "history", "diag_history", "stage_params", "inputs", "constrained"}: what the caller logs to
        MLflow (diag_history: the violation term's diagnostic rows, empty for a vanilla model).
    """
    set_threads(job.threads)
    problem, norm, data = load_training_data(params, job.problem, job.variant)
    tp, mp, term = params.train.for_problem(job.problem), params.model, params.loss_term(job.variant, job.problem)
    precision = job.precision or train_precision(params, job.problem, job.threads).precision
    tp = tp.model_copy(update={"precision": precision})  # the model file records the precision it trained at
    config = job_config(params, job, tp, data)
    curve = Path("gt") / job.problem / "curve.parquet"
    uses_curve = term is not None and term.uses_curve
    trainer = _job_trainer(params, job, (problem, norm, data), tp, config, curve if uses_curve else None)
    on_log = None
    if report is not None:
        report(job.name, trainer.state.step, trainer.total_steps)
        on_log = lambda step, _averages: report(job.name, step, trainer.total_steps)  # noqa: E731
    summary = trainer.fit(progress=progress, on_log=on_log)
    if report is not None:
        report(job.name, summary["steps"], trainer.total_steps)
    metrics = write_model_files(job, trainer, summary, config=config, norm=norm)
    return {
        "metrics": metrics,
        "history": summary["history"],
        "diag_history": summary["diag_history"],
        "stage_params": {"model": mp.model_dump(), "train": tp.model_dump(), "loss": config["loss"]},
        "inputs": [Path("data") / job.problem] + ([curve] if uses_curve else []),
        "constrained": term is not None,
    }


def job_config(params, job: TrainJob, tp, data: TrainData) -> dict:
    """The model file's "config" (and the resume key's params): job, model, train (tp, resolved), loss, sizes."""
    term = params.loss_term(job.variant, job.problem)
    return {
        "problem": job.problem,
        "variant": job.variant,
        "seed": job.seed,
        "model": params.model.model_dump(),
        "train": tp.model_dump(),
        "loss": term.model_dump() if term is not None else {},
        "problem_options": params.problem[job.problem].model_dump(),
        "n_train": len(data.x_train),
        "n_val": len(data.x_val),
    }


def _job_trainer(params, job: TrainJob, loaded, tp, config: dict, curve: Path | None) -> Trainer:
    """The job's Trainer on its checkpoint, a stale one (other params, data or code: the resume key) discarded.

    loaded: (problem, normaliser, TrainData).  curve: mu_GT's curve file when the loss reads it, else None.
    """
    problem, norm, data = loaded
    paths = job.paths()
    key = training_resume_key(  # the thread count is in the key: it sets the numerics, the model file omits it
        problem=problem,
        config={**config, "threads": job.threads},
        tensors=(data.x_train, data.y_train, data.x_val, data.y_val),
        curve=curve,
    )
    discard_stale_checkpoint(paths["checkpoint"], key)
    trainer = build_trainer(
        problem,
        norm,
        data,
        model_params=params.model,
        train_params=tp,
        term=params.loss_term(job.variant, job.problem),
        seed=job.seed,
        gt_dir=Path("gt") / job.problem,
        device=str(device(params)),
        checkpoint_path=str(paths["checkpoint"]),
        extra_state={"resume_key": key},
        diag_every=getattr(tp, "diag_every", DIAG_EVERY),
    )
    if trainer.state.epoch >= tp.epochs:  # a sweep over another arm's params: this model is reused, not retrained
        logger.info("%s/%s: its finished checkpoint matches params, data and code: reused", job.problem, job.name)
    return trainer


def write_model_files(job: TrainJob, trainer: Trainer, summary: dict, *, config: dict, norm) -> dict:
    """Write the model file, its metrics (.json), loss curve (.csv, .png) and, with a violation term, diagnostics.

    Returns:
        the metrics dict written.
    """
    paths = job.paths()
    raw, ema = trainer.state_dicts()
    write_torch(  # the optimizer's state is training state: it stays in the checkpoint (half the file, 2x the load)
        {
            "config": config,
            "normaliser": norm.to_dict(),
            "model": raw,
            "ema": ema,
            "history": summary["history"],
            "val_history": summary["val_history"],
        },
        paths["model"],
    )
    metrics = {
        "steps": summary["steps"],
        "epochs": summary["epochs"],
        "wall_s": summary["wall_time_s"],
        "steps_per_s": summary["steps"] / max(summary["wall_time_s"], 1e-9),
        "threads": job.threads,
        "final": summary["final"],
        "val": summary["val"],
        "n_train": config["n_train"],
        "n_val": config["n_val"],
    }
    write_json(metrics, paths["metrics"])
    title, constrained = f"{job.problem}-{job.name}", trainer.loss.constrained
    write_curve(summary["history"], paths["curve"], paths["plot"], title=title, constrained=constrained)
    write_val_curve(summary["val_history"], paths["val_curve"])
    if constrained:  # header only when no diagnostic step came (fewer than diag_every steps, or diag_every 0)
        write_diagnostics(
            summary["diag_history"], paths["diag"], paths["diag_plot"], title=title, edges=trainer.diag_edges
        )
    return metrics


def _write_csv(rows: list[dict], columns, path: Path) -> None:
    lines = [",".join(columns)] + [",".join(f"{r.get(c, 0.0):.6g}" for c in columns) for r in rows]
    write_bytes_atomic(("\n".join(lines) + "\n").encode(), path)


def write_curve(rows: list[dict], csv: Path, plot: Path, *, title: str, constrained: bool) -> None:
    """The loss curve, log windows' means: CURVE_COLUMNS as csv, L_diff (and V / mu_GT when constrained, the
    x0 term's beside it) as png."""
    _write_csv(rows, CURVE_COLUMNS, csv)
    fig = new_figure(figsize=(5, 3))
    ax = fig.add_subplot()
    ax.plot([r["step"] for r in rows], [r["l_diff"] for r in rows], label="L_diff")
    if constrained:
        ax.plot([r["step"] for r in rows], [r["ratio_mean"] for r in rows], label="V / mu_GT")
    if any(r.get("x0_ratio_mean", 0.0) > 0 for r in rows):  # both terms: the x0 term's too
        ax.plot([r["step"] for r in rows], [r["x0_ratio_mean"] for r in rows], label="w V(x^0) / s")
    ax.set_yscale("log"), ax.set_xlabel("step"), ax.legend(), ax.set_title(title)
    save_figure(fig, plot)


def write_val_curve(rows: list[dict], csv: Path) -> None:
    """The validation losses (Trainer.fit's val_history: {"epoch", "step", "raw": {..}, "ema": {..}} rows) as
    VAL_COLUMNS; the header only when there is no val split."""
    flat = [
        {"epoch": r["epoch"], "step": r["step"], **{f"{w}_{k}": v for w in ("raw", "ema") for k, v in r[w].items()}}
        for r in rows
    ]
    _write_csv(flat, VAL_COLUMNS, csv)


def write_diagnostics(rows: list[dict], csv: Path, plot: Path, *, title: str, edges) -> None:
    """The violation term's diagnostic rows (diffusion.diagnostics.diag_row): diag_columns as csv (nan where a
    bucket saw no rows), V / mu_GT, mu_GT and the gradient-norm ratio per bucket as png."""
    _write_csv(rows, diag_columns(edges), csv)
    fig = new_figure(figsize=(12, 3.4))
    draw_diagnostics(fig, rows, edges, title=title)
    save_figure(fig, plot)


def train_workers(requested: int | str, threads: int, cores: int | None = None, jobs: int | None = None) -> int:
    """Models trained at once: runtime.train_workers ("auto": as many as the cores hold at `threads` each), fewer
    where workers x threads would exceed the cores or the `jobs` there are (the thread count per model sets its
    numerics and stays; only how many run at once, which never does, follows the machine)."""
    cores = cores or os.cpu_count() or 1
    fit = max(1, cores // threads)
    workers = min(fit if requested == "auto" else requested, fit, jobs or fit)
    if requested != "auto" and workers < requested:
        logger.info("train: %d models at once, not %d: %d cores, %d threads each", workers, requested, cores, threads)
    return max(1, workers)


def _train_in_worker(params, job: TrainJob, queue) -> dict:
    setup_logging()
    return train_model(params, job, progress=False, report=lambda *item: queue.put(item))


def _follow(queue, bar) -> None:
    """Move `bar` to the steps the workers report, (name, step, total) items, until a None item."""
    steps, totals = {}, {}
    for name, step, total in iter(queue.get, None):
        steps[name], totals[name] = step, total
        bar.total, bar.n = sum(totals.values()), sum(steps.values())
        bar.refresh()


def train_models(params, jobs: list[TrainJob], *, workers: int, on_done) -> None:
    """Train `jobs`, `workers` at once in spawned processes (the longest first: constrained before vanilla, more
    epochs first), calling on_done(job, result) in this process as each one ends.

    A failing model does not stop the others: every model that trains is written, then the first failure is
    raised: as it is when every failure is a bad input (io.InputError, SystemExit: its message names the file or
    param), else as a RuntimeError naming it (a failed model's checkpoint lets a rerun resume it).
    """
    cost = lambda j: params.train.for_problem(j.problem).epochs * (2 if params.loss_term(j.variant) else 1)  # noqa: E731
    order, failures = sorted(jobs, key=cost, reverse=True), []

    def finish(job, result_of) -> None:
        try:
            result = result_of()
        except (Exception, SystemExit) as err:  # noqa: BLE001 - reported, and raised after the other models
            logger.error("training %s/%s failed: %s", job.problem, job.name, err)
            failures.append((job, err))
            return
        logger.info("trained %s/%s in %.0f s", job.problem, job.name, result["metrics"]["wall_s"])
        on_done(job, result)

    if workers <= 1 or len(jobs) <= 1:
        for job in order:
            finish(job, lambda job=job: train_model(params, job))
    else:
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no inherited torch or OpenMP threads
        desc = f"train {jobs[0].problem}: {len(jobs)} models, {workers} at once"
        with ctx.Manager() as manager, tqdm(desc=desc, unit="step") as bar:
            queue = manager.Queue()  # the workers' progress, (name, step, total)
            follower = threading.Thread(target=_follow, args=(queue, bar), daemon=True)
            follower.start()
            with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
                futures = {pool.submit(_train_in_worker, params, job, queue): job for job in order}
                for fut in as_completed(futures):
                    finish(futures[fut], fut.result)
            queue.put(None)
            follower.join()
    if failures:
        job, err = failures[0]
        if all(isinstance(e, (InputError, SystemExit)) for _, e in failures):
            raise err  # a bad input file or param, named by its message: the stage prints it, with no traceback
        raise RuntimeError(
            f"{len(failures)} of {len(jobs)} models failed; first: {job.problem}/{job.name}: {err}"
        ) from err
