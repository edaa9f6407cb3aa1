"""DVC stage `train`: one denoiser per (problem, variant, seed); vanilla or constraint-aligned loss."""
import argparse
import os
from pathlib import Path

import pyarrow as pa
import torch

from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.train import discard_stale_checkpoint, load_checkpoint, train_denoiser
from trajdiff.io import new_figure, save_figure, write_bytes_atomic, write_json
from trajdiff.models import build_model, config_hash, load_mu_curve, load_normaliser, split_tensors
from trajdiff.runtime import device, load_params, problem_from, set_threads
from trajdiff.tracking import stage_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    ap.add_argument("--variant", required=True, choices=["vanilla", "constrained"])
    ap.add_argument("--seed", required=True, type=int)
    args = ap.parse_args()
    params = load_params()
    set_threads(params.train.threads)
    problem, tp, mp = problem_from(params, args.problem), params.train, params.model
    key = f"{args.variant}-{args.seed}"
    data, out = Path("data") / args.problem, Path("models") / args.problem / f"{key}.pt"
    ckpt = Path("checkpoints") / args.problem / f"{key}.pt"
    norm = load_normaliser(data)
    x_tr, y_tr = split_tensors(problem, norm, data, "train")
    x_va, y_va = split_tensors(problem, norm, data, "val")
    constrained = args.variant == "constrained"
    loss_params = params.loss.constrained.model_dump() if constrained else {}
    config = {"problem": args.problem, "variant": args.variant, "seed": args.seed, "model": mp.model_dump(),
              "train": tp.model_dump(), "loss": loss_params,
              "problem_options": params.problem[args.problem].model_dump(),
              "n_train": len(x_tr), "n_val": len(x_va)}
    # Resume only a checkpoint written for exactly this configuration.
    discard_stale_checkpoint(ckpt, config_hash(config))
    ckpt.parent.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(args.seed)  # weight initialisation
    model = build_model(problem, mp)
    schedule = DDPMSchedule(n_steps=mp.diffusion_steps)
    loss_kwargs = dict(prediction=mp.prediction, p_uncond=tp.p_uncond, **loss_params)
    stage_params = {"model": mp.model_dump(), "train": tp.model_dump(), "loss": loss_params,
                    "n_train": len(x_tr), "n_val": len(x_va)}
    with stage_run("train", profile=params.profile, params=stage_params, problem=args.problem,
                   variant=args.variant, seed=args.seed) as run:
        logged = []
        summary = train_denoiser(
            model, schedule, x_train=x_tr, y_train=y_tr, x_val=x_va, y_val=y_va,
            violation_fn=problem.model_violation(norm) if constrained else None,
            mu_curve=load_mu_curve(Path("gt") / args.problem) if constrained else None,
            loss_kwargs=loss_kwargs, epochs=tp.epochs, batch_size=tp.batch_size, lr=tp.lr, lr_schedule=tp.lr_schedule,
            warmup_steps=tp.warmup_steps, lr_min_ratio=tp.lr_min_ratio, grad_clip=tp.grad_clip, precision=tp.precision,
            ema_decay=tp.ema_decay, seed=args.seed, checkpoint_path=str(ckpt), log_every=tp.log_every,
            on_log=lambda step, avg: logged.append({"step": step, **avg}),
            extra_state={"config_hash": config_hash(config)}, device=str(device()),
            val_every=tp.val_every, checkpoint_epochs=tp.checkpoint_every)
        ema_model = build_model(problem, mp)
        ema_model.load_state_dict(model.state_dict())
        summary["ema"].copy_to(ema_model)
        final = {"config": config, "normaliser": norm.to_dict(), "model": model.state_dict(),
                 "ema": ema_model.state_dict(), "optimizer": load_checkpoint(ckpt)["optimizer"],
                 "history": summary["history"], "val_history": summary["val_history"]}
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        torch.save(final, tmp)
        os.replace(tmp, out)
        ckpt.unlink(missing_ok=True)

        metrics = {"steps": summary["steps"], "epochs": summary["epochs"], "wall_s": summary["wall_time_s"],
                   "steps_per_s": summary["steps"] / max(summary["wall_time_s"], 1e-9),
                   "final": summary["final"], "val": summary["val"], "n_train": len(x_tr), "n_val": len(x_va)}
        name = f"{args.problem}-{key}"
        write_json(metrics, Path("metrics/train") / f"{name}.json")
        rows = summary["history"]
        cols = ["step", "loss", "l_diff", "l_vio", "ratio_mean", "floor_frac"]
        csv = "\n".join([",".join(cols)] + [",".join(f"{r.get(c, 0.0):.6g}" for c in cols) for r in rows]) + "\n"
        write_bytes_atomic(csv.encode(), Path("plots/train") / f"{name}.csv")
        fig = new_figure(figsize=(5, 3))
        ax = fig.add_subplot()
        ax.plot([r["step"] for r in rows], [r["l_diff"] for r in rows], label="L_diff")
        if constrained:
            ax.plot([r["step"] for r in rows], [r["ratio_mean"] for r in rows], label="V / mu_GT")
        ax.set_yscale("log"), ax.set_xlabel("step"), ax.legend(), ax.set_title(name)
        save_figure(fig, Path("plots/train") / f"{name}.png")
        run.log_metrics(metrics)
        run.log_series(rows)
        run.log_artifact(Path("plots/train") / f"{name}.png")
        run.log_artifact(out, "model")


if __name__ == "__main__":
    main()
