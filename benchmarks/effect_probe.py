"""Quick, out-of-DVC probe of the constrained-vs-vanilla effect for one problem and one training recipe.

Trains one model per (variant, seed) on the data of the DVC workspace (`data/<problem>`, `gt/<problem>`),
samples the first n *val* problems with the params' sampler, and prints Table 1 statistics per model.
It is for choosing a recipe before a full `dvc exp run`; its numbers are not the pipeline's results.
A probe decides, so it never reads the test problems (spec §6): `--split test` is refused.

A variant with a constraint term (the paper's, or constrained_x0's x0-estimate term, whose options default to
X0TermParams' when params have no loss.constrained_x0, or constrained_both's two) takes the overrides of its kinds
(--lam / --mu-mode, --x0-lam / --x0-weight; --k-max for both) and reports its term's diagnostics per
diffusion-step bucket (diffusion.diagnostics, means over the last quarter of training): V/mu_GT, mu_GT and the
term's gradient norm over L_diff's.

    .venv/bin/python benchmarks/effect_probe.py --problem tabletop --epochs 220 --lr-schedule cosine \
        --variants vanilla constrained --seeds 0 --n-problems 100 --threads 1
    .venv/bin/python benchmarks/effect_probe.py --problem twocar --variants constrained_x0 --x0-lam 3e-3 --k-max 50
    .venv/bin/python benchmarks/effect_probe.py --problem twocar --variants constrained_both --x0-lam 1e-3
"""

import argparse
import itertools
import time
from pathlib import Path

import pandas as pd
import torch
from probe_rows import emit  # benchmarks/probe_rows.py (scripts run from benchmarks/ on sys.path)

from trajdiff.arms import get_arm
from trajdiff.dataset.generate import params_from_table
from trajdiff.dataset.splits import SplitRoleError, check_split_use, evaluation_problems
from trajdiff.diffusion.diagnostics import bucket_labels
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.trainer import TrainData
from trajdiff.evaluation.paper_tables import violation_stats
from trajdiff.infra.config import X0TermParams
from trajdiff.infra.runtime import load_params, set_threads
from trajdiff.modeling.models import load_normaliser, split_tensors
from trajdiff.modeling.sampler import model_samples, samples_table
from trajdiff.modeling.training import build_trainer, train_precision
from trajdiff.problems import problem_from
from trajdiff.report.term_diagnostics import tail_means


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="tabletop")
    ap.add_argument("--variants", nargs="+", default=["vanilla", "constrained"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--epochs", type=int)
    ap.add_argument("--lr", type=float)
    ap.add_argument("--lr-schedule", choices=["constant", "cosine"])
    ap.add_argument("--warmup-steps", type=int)
    ap.add_argument("--lam", type=float)
    ap.add_argument("--mu-mode", choices=["curve", "per_sample"])
    ap.add_argument("--mu-draws", type=int, help="per_sample mu_GT's forward draws per row (the term's own cost)")
    ap.add_argument("--k-max", type=int, help="the constraint term only on 0-based steps t <= K (either term)")
    ap.add_argument("--x0-lam", type=float, help="lambda of constrained_x0's x0-estimate term")
    ap.add_argument("--x0-weight", choices=["alpha_bar", "snr", "none"], help="w(k) of the x0-estimate term")
    ap.add_argument("--width", type=int, help="ResMLP width")
    ap.add_argument("--denoiser", choices=["mlp", "unet"])
    ap.add_argument("--base-width", type=int, help="U-Net base width")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--precision", choices=["fp32", "bf16"], help="training precision (sampling keeps the params')")
    ap.add_argument("--split", default="val", help="problems to score: val (test is refused: probes decide)")
    ap.add_argument("--n-problems", type=int, default=200)
    ap.add_argument("--n-samples", type=int, default=10)
    ap.add_argument(
        "--guidance", nargs="+", type=float, help="CFG weights w to sample each model at (default: the params')"
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--train-check", type=int, default=0, help="also score the first N train problems (fit vs generalisation)"
    )
    ap.add_argument("--out", help="append one JSON line per model to this file")
    args = ap.parse_args()
    try:
        check_split_use(args.split, user="effect_probe")
    except (SplitRoleError, ValueError) as err:
        raise SystemExit(f"effect_probe: {err}") from None
    params = load_params()
    set_threads(args.threads)
    tp, mp = params.train.for_problem(args.problem), params.model
    tp = tp.model_copy(
        update={
            k: v
            for k, v in dict(
                epochs=args.epochs,
                lr=args.lr,
                lr_schedule=args.lr_schedule,
                warmup_steps=args.warmup_steps,
                batch_size=args.batch_size,
                precision=args.precision,
            ).items()
            if v is not None
        }
    )
    if tp.precision == "auto":  # as the train stage resolves it: bf16 only where native and measured faster
        choice = train_precision(params, args.problem, args.threads)
        print(f"train precision auto -> {choice.precision} ({choice.reason})", flush=True)
        tp = tp.model_copy(update={"precision": choice.precision})
    mp = mp.model_copy(
        update={
            k: v
            for k, v in dict(mlp_width=args.width, denoiser=args.denoiser, base_width=args.base_width).items()
            if v is not None
        }
    )
    problem = problem_from(params, args.problem)
    data = Path("data") / args.problem
    norm = load_normaliser(data)
    ids, p = evaluation_problems(
        problem,
        pd.read_parquet(data / "problems.parquet"),
        args.split,
        args.n_problems,
        data_seed=params.generate[args.problem].seed,
        user="effect_probe",
    )
    sets = [(args.split, ids, p)]
    if args.train_check:
        train = pd.read_parquet(data / "problems.parquet").query("split == 'train'").head(args.train_check)
        sets.append(("train", train.problem_id.to_numpy(), params_from_table(problem, train)))
    schedule = DDPMSchedule(n_steps=mp.diffusion_steps)
    for seed in args.seeds:
        for variant in args.variants:
            term = variant_term(params, variant, args)  # the arm's term, with the overrides
            constrained = term is not None
            x_tr, y_tr = split_tensors(problem, norm, data, "train", near_best=get_arm(variant).near_best)
            t0 = time.perf_counter()
            trainer = build_trainer(  # the train stage's model, loss and Trainer, with this probe's overrides
                problem,
                norm,
                TrainData(x_tr, y_tr),
                model_params=mp,
                train_params=tp,
                term=term,
                seed=seed,
                gt_dir=Path("gt") / args.problem,
                diag_every=100,
            )
            res = trainer.fit(progress=False)
            train_s = time.perf_counter() - t0
            model = trainer.ema_model().eval()
            for (split, ids, p), w in itertools.product(
                sets, args.guidance or [params.sampling.guidance[args.problem]]
            ):
                cfg = params.sampling.model_copy(update={"guidance": {**params.sampling.guidance, args.problem: w}})
                x, sample_s = model_samples(
                    problem,
                    model,
                    schedule,
                    norm,
                    p,
                    n_samples=args.n_samples,
                    prediction=mp.prediction,
                    cfg=cfg,
                    generator=torch.Generator().manual_seed(seed),
                    progress=False,
                )
                t = samples_table(problem, x, p, ids, n_samples=args.n_samples, method=variant, model_seed=seed)
                t = t.to_pandas()
                row = {
                    "problem": args.problem,
                    "split": split,
                    "data": str(Path.cwd()),
                    "variant": variant,
                    "seed": seed,
                    "guidance": w,
                    "n_train": len(x_tr),
                    "steps": res["steps"],
                    "train_s": round(train_s, 1),
                    "sample_ms": round(1e3 * sample_s, 2),
                    "train": tp.model_dump(
                        include={"epochs", "lr", "lr_schedule", "warmup_steps", "batch_size", "precision"}
                    ),
                    "denoiser": mp.denoiser,
                    "width": mp.mlp_width if mp.denoiser == "mlp" else mp.base_width,
                    "loss": term.model_dump() if constrained else {},
                    "diag": diag_summary(res["diag_history"]),
                    **violation_stats(t.violation.to_numpy()),
                    "terms_mean": {c: float(t[c].mean()) for c in t.columns if c.startswith("v_")},
                }
                emit(row, args.out)


def variant_term(params, variant: str, args):
    """The variant's constraint-term params for args.problem with this probe's overrides, or None (the plain loss).

    An arm with both terms (arms.Arm: violation_term and x0_term) takes the paper's overrides on its own keys and the
    x0 ones (--x0-lam, --x0-weight) on its x0 term; --k-max goes to both.
    """
    arm = get_arm(variant)
    if not (arm.violation_term or arm.x0_term):
        return None
    own = variant in params.loss
    x0_update = dict(lam=args.x0_lam, weight=args.x0_weight, k_max=args.k_max)
    x0_update = {k: v for k, v in x0_update.items() if v is not None}
    if not arm.violation_term:
        term = params.loss_term(variant, args.problem) if own else X0TermParams()
        return term.model_copy(update=x0_update)
    term = params.loss_term(variant if own else "constrained", args.problem)
    own_keys = dict(lam=args.lam, mu_mode=args.mu_mode, mu_draws=args.mu_draws, k_max=args.k_max)
    update = {k: v for k, v in own_keys.items() if v is not None}
    if arm.x0_term:
        update["x0"] = (term.x0 or X0TermParams()).model_copy(update=x0_update)
    return term.model_copy(update=update)


def diag_summary(rows: list[dict]) -> dict:
    """Per bucket, the means over the last quarter of the diagnostic rows (report.term_diagnostics.tail_means): V/mu_GT,
    mu_GT, g_vio / g_diff."""
    keys = ["g_ratio"] + [f"{s}_{b}" for b in bucket_labels() for s in ("ratio", "mu", "g_ratio")]
    m = {k: (None if v != v else round(v, 4)) for k, v in tail_means(rows, keys).items()}
    return {
        "g_ratio": m["g_ratio"],
        **{b: {s: m[f"{s}_{b}"] for s in ("ratio", "mu", "g_ratio")} for b in bucket_labels()},
    }


if __name__ == "__main__":
    main()
