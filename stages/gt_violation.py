"""DVC stage `gt_violation`: the ground-truth violation curve over all diffusion steps (paper Fig. 4-6)."""

import argparse
from pathlib import Path

import pyarrow as pa
import torch

from trajdiff.dataset.generate import load_split
from trajdiff.dataset.gt_violation import pick_points, plot_corruption, plot_curve, violation_curve
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.io import new_figure, save_figure, write_bytes_atomic, write_json, write_parquet
from trajdiff.infra.runtime import load_params, run_stage, set_up, setup_logging
from trajdiff.infra.tracking import stage_run
from trajdiff.modeling.models import load_normaliser
from trajdiff.problems import problem_from


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    set_up(params)
    problem, cfg = problem_from(params, args.problem), params.gt_violation
    data, out = Path("data") / args.problem, Path("gt") / args.problem
    norm = load_normaliser(data, problem)
    x, p, _ = load_split(problem, data, "train")
    gen = torch.Generator().manual_seed(cfg.seed)
    idx = pick_points(len(x), cfg.n_points, gen)
    schedule = DDPMSchedule(n_steps=params.model.diffusion_steps)
    stage_params = {"gt_violation": cfg.model_dump(), "model.diffusion_steps": params.model.diffusion_steps}
    with stage_run(
        "gt_violation", profile=params.profile, params=stage_params, problem=args.problem, inputs=[data]
    ) as run:
        curve = violation_curve(problem, norm, schedule, x[idx], p[idx], n_draws=cfg.n_draws, generator=gen)
        write_parquet(pa.Table.from_pandas(curve, preserve_index=False), out / "curve.parquet")
        write_bytes_atomic(curve[["t", "mean", "q025", "q975"]].to_csv(index=False).encode(), out / "curve.csv")
        fig = new_figure(figsize=(5, 3.5))
        plot_curve(fig.add_subplot(), curve, title=f"{args.problem}: ground-truth violation")
        save_figure(fig, out / "curve.png")
        fig = new_figure(figsize=(14, 2.6))
        plot_corruption(fig, problem, norm, schedule, x[idx[0]], p[idx[0]], generator=gen)
        save_figure(fig, out / "corruption.png")
        metrics = {
            "mu_t0": curve["mean"].iloc[0],
            "mu_t10": curve["mean"].iloc[min(10, len(curve) - 1)],
            "mu_tmax": curve["mean"].iloc[-1],
            "n_points": int(len(idx)),
            "n_draws": cfg.n_draws,
        }
        write_json(metrics, Path("metrics/gt_violation") / f"{args.problem}.json")
        run.log_metrics(metrics)
        run.log_series([{"step": int(r.t), "gt_mean": r.mean, "gt_q975": r.q975} for r in curve.itertuples()])
        for f in ("curve.png", "corruption.png", "curve.parquet"):
            run.log_artifact(out / f)


if __name__ == "__main__":
    run_stage(main)
