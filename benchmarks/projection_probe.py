"""Probe of terminal projection (trajdiff.online.projection) on the val samples of the DVC workspace.

For each arm's val samples (`samples/val/<problem>/<arm>.parquet`) and each (steps, lr), projects every sample
with batched Adam on V and prints one JSON line: feasible per mille before and after, mean V, how far the
samples moved (|Δt_f| / t_f and the RMS control change in the normalised box) and the projection's wall
time per sample on the threads given, beside the arm's own sampling time per sample (measured in one run).
A probe decides, so it reads val only (spec §6).

    .venv/bin/python benchmarks/projection_probe.py --problem tabletop --arms constrained-0 uniform \
        --steps 30 100 300 --lr 0.01 0.03 --threads 1
    .venv/bin/python benchmarks/projection_probe.py --problem tabletop --arms constrained-0 --steps 300 --lr 0.03 \
        --precision fp64 fp32 --stall-window 0 50 --stall-ratio 0.5 --threads 2   # every combination, in turn
"""

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from probe_rows import emit  # benchmarks/probe_rows.py (scripts run from benchmarks/ on sys.path)

from trajdiff.dataset.splits import evaluation_problems
from trajdiff.infra.runtime import load_params
from trajdiff.modeling.models import load_normaliser
from trajdiff.online.projection import project
from trajdiff.problems import FEASIBLE_TOL, problem_from


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="tabletop")
    ap.add_argument("--arms", nargs="+", default=["constrained-0", "vanilla-0", "uniform"])
    ap.add_argument("--steps", nargs="+", type=int, default=[30, 100, 300])
    ap.add_argument("--lr", nargs="+", type=float, default=[0.01])
    ap.add_argument("--precision", nargs="+", choices=["fp64", "fp32"], default=["fp64"])
    ap.add_argument("--stall-window", nargs="+", type=int, default=[0], help="0: no stall stop")
    ap.add_argument("--stall-ratio", nargs="+", type=float, default=[0.5])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="append the JSON lines to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = load_params()
    problem = problem_from(params, args.problem)
    data = Path("data") / args.problem
    norm = load_normaliser(data)
    sp = params.sample_sizes[args.problem]
    ids, p_all = evaluation_problems(
        problem,
        pd.read_parquet(data / "problems.parquet"),
        "val",
        sp.n_val_problems,
        data_seed=params.generate[args.problem].seed,
        user="projection_probe",
    )
    p_by_id = dict(zip(ids, p_all))
    for arm in args.arms:
        df = pd.read_parquet(Path("samples/val") / args.problem / f"{arm}.parquet")
        if arm == "uniform":
            df = df[df.model_seed == df.model_seed.min()]
        timing = Path("metrics/sample/val") / args.problem / f"{arm}.json"
        t_sample = json.loads(timing.read_text())["sample_time_per_sample_s"] if timing.exists() else 0.0
        x0, p = np.stack(df.x.to_numpy()), np.stack([p_by_id[i] for i in df.problem_id])
        v0 = df.violation.to_numpy()
        grid = itertools.product(args.steps, args.lr, args.precision, args.stall_window, args.stall_ratio)
        for steps, lr, precision, window, ratio in grid:
            if window == 0 and ratio != args.stall_ratio[0]:
                continue  # the ratio means nothing without a window
            opts = dict(steps=steps, lr=lr, precision=precision, stall_window=window, stall_ratio=ratio)
            res = project(problem, norm, x0, p, **opts)
            dz = norm.x_to_unit(res.x) - norm.x_to_unit(x0)
            row = {
                "problem": args.problem,
                "split": "val",
                "arm": arm,
                **opts,
                "n": len(x0),
                "feasible_permille_raw": 1000 * float((v0 < FEASIBLE_TOL).mean()),
                "feasible_permille": 1000 * float((res.violation < FEASIBLE_TOL).mean()),
                "v_mean_raw": float(v0.mean()),
                "v_mean": float(res.violation.mean()),
                "v_q25": float(np.quantile(res.violation, 0.25)),
                "tf_rel_change_mean": float(np.mean(np.abs(res.x[:, 0] - x0[:, 0]) / x0[:, 0])),
                "control_rms_change": float(np.sqrt(np.mean(dz[:, 1:] ** 2))),
                "steps_taken_mean": float(res.steps_taken.mean()),
                "projection_s_per_sample": res.wall_s / len(x0),
                "sampling_s_per_sample": t_sample,
                "threads": args.threads,
            }
            emit(row, args.out)


if __name__ == "__main__":
    main()
