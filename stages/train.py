"""DVC stage `train`: one denoiser per (problem, trained arm, seed), with the loss its arm names."""

import argparse
from pathlib import Path

import torch

from trajdiff.arms import ARMS
from trajdiff.diffusion.checkpoint import discard_stale_checkpoint
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.train import TrainData, Trainer
from trajdiff.io import new_figure, save_figure, write_bytes_atomic, write_json, write_torch
from trajdiff.models import build_model, load_mu_curve, load_normaliser, split_tensors, training_resume_key
from trajdiff.runtime import load_params, problem_from, run_stage, set_up, setup_logging
from trajdiff.tracking import stage_run

CURVE_COLUMNS = ("step", "loss", "l_diff", "l_vio", "ratio_mean", "floor_frac", "grad_norm")


def main() -> None:
    setup_logging()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--variant", required=True, choices=[a for a, arm in ARMS.items() if arm.trained])
    ap.add_argument("--seed", required=True, type=int)
    args = ap.parse_args()
    params = load_params()
    dev = set_up(params)
    problem, tp, mp, term = (
        problem_from(params, args.problem),
        params.train.for_problem(args.problem),
        params.model,
        params.loss_term(args.variant),
    )
    key, name = f"{args.variant}-{args.seed}", f"{args.problem}-{args.variant}-{args.seed}"
    data, out = Path("data") / args.problem, Path("models") / args.problem / f"{args.variant}-{args.seed}.pt"
    ckpt = Path("checkpoints") / args.problem / f"{key}.pt"
    norm = load_normaliser(data, problem)
    x_tr, y_tr = split_tensors(problem, norm, data, "train")
    x_va, y_va = split_tensors(problem, norm, data, "val")
    loss_params = term.model_dump() if term is not None else {}
    config = {
        "problem": args.problem,
        "variant": args.variant,
        "seed": args.seed,
        "model": mp.model_dump(),
        "train": tp.model_dump(),
        "loss": loss_params,
        "problem_options": params.problem[args.problem].model_dump(),
        "n_train": len(x_tr),
        "n_val": len(x_va),
    }
    torch.manual_seed(args.seed)  # weight initialisation
    model = build_model(problem, mp)
    schedule = DDPMSchedule(n_steps=mp.diffusion_steps)
    curve = Path("gt") / args.problem / "curve.parquet"
    loss = HybridLoss.from_params(
        schedule,
        prediction=mp.prediction,
        p_uncond=tp.p_uncond,
        term=term,
        violation_fn=problem.model_violation(norm) if term else None,
        mu_curve=load_mu_curve(curve.parent) if term else None,
        clip=norm.unit_bounds(x_tr),
    )
    uses_curve = loss.constrained and loss.opts.mu_mode == "curve"
    key = training_resume_key(
        problem=problem, config=config, tensors=(x_tr, y_tr, x_va, y_va), curve=curve if uses_curve else None
    )
    discard_stale_checkpoint(ckpt, key)  # resume only a checkpoint of exactly these params, data, curve and code
    trainer = Trainer(
        model,
        schedule,
        loss,
        TrainData(x_tr, y_tr, x_va, y_va),
        tp,
        seed=args.seed,
        device=str(dev),
        checkpoint_path=str(ckpt),
        extra_state={"resume_key": key},
    )
    stage_params = {
        "model": mp.model_dump(),
        "train": tp.model_dump(),
        "loss": loss_params,
        "n_train": len(x_tr),
        "n_val": len(x_va),
    }
    with stage_run(
        "train",
        profile=params.profile,
        params=stage_params,
        problem=args.problem,
        variant=args.variant,
        seed=args.seed,
        inputs=[data] + ([curve] if uses_curve else []),
    ) as run:
        summary = trainer.fit()
        raw, ema = trainer.state_dicts()
        write_torch(
            {
                "config": config,
                "normaliser": norm.to_dict(),
                "model": raw,
                "ema": ema,
                "optimizer": trainer.opt.state_dict(),
                "history": summary["history"],
                "val_history": summary["val_history"],
            },
            out,
        )
        ckpt.unlink(missing_ok=True)

        metrics = {
            "steps": summary["steps"],
            "epochs": summary["epochs"],
            "wall_s": summary["wall_time_s"],
            "steps_per_s": summary["steps"] / max(summary["wall_time_s"], 1e-9),
            "final": summary["final"],
            "val": summary["val"],
            "n_train": len(x_tr),
            "n_val": len(x_va),
        }
        write_json(metrics, Path("metrics/train") / f"{name}.json")
        rows = summary["history"]
        csv = (
            "\n".join(
                [",".join(CURVE_COLUMNS)] + [",".join(f"{r.get(c, 0.0):.6g}" for c in CURVE_COLUMNS) for r in rows]
            )
            + "\n"
        )
        write_bytes_atomic(csv.encode(), Path("plots/train") / f"{name}.csv")
        fig = new_figure(figsize=(5, 3))
        ax = fig.add_subplot()
        ax.plot([r["step"] for r in rows], [r["l_diff"] for r in rows], label="L_diff")
        if loss.constrained:
            ax.plot([r["step"] for r in rows], [r["ratio_mean"] for r in rows], label="V / mu_GT")
        ax.set_yscale("log"), ax.set_xlabel("step"), ax.legend(), ax.set_title(name)
        save_figure(fig, Path("plots/train") / f"{name}.png")
        run.log_metrics(metrics)
        run.log_series(rows)
        run.log_artifact(Path("plots/train") / f"{name}.png")
        run.log_artifact(out, "model")


if __name__ == "__main__":
    run_stage(main)
