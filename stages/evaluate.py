"""DVC stage `evaluate`: Table 1 (raw-sample violation) with problem-bootstrap CIs, and its figures."""
import argparse
from pathlib import Path

from trajdiff.evaluate import load_samples, paired_bootstrap, table1, table1_frame
from trajdiff.io import write_bytes_atomic, write_json
from trajdiff.report import violation_cdf_figure, violation_hist_figure
from trajdiff.runtime import load_params
from trajdiff.tracking import stage_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problem", required=True)
    args = ap.parse_args()
    params = load_params()
    if args.problem not in params.problems:
        raise SystemExit(f"problem {args.problem!r} is not in params.problems {list(params.problems)}")
    cfg, out = params.evaluate, Path("tables") / args.problem
    samples = load_samples(Path("samples") / args.problem, params.seeds)
    stage_params = {"evaluate": cfg.model_dump(), "seeds": list(params.seeds)}
    with stage_run("evaluate", profile=params.profile, params=stage_params, problem=args.problem) as run:
        t1 = table1(samples)
        boot = {stat: paired_bootstrap(samples, stat=stat, n_boot=cfg.bootstrap, seed=cfg.seed)
                for stat in ("q25", "feasible_permille")}
        write_json({"table1": t1, "bootstrap": boot, "profile": params.profile}, out / "table1.json")
        write_bytes_atomic(table1_frame(t1).to_csv(index=False).encode(), out / "table1.csv")
        violation_cdf_figure(samples, out / "violation_cdf.png", title=f"{args.problem}: violation of raw samples")
        violation_hist_figure(samples, out / "violation_hist.png", title=f"{args.problem}: violation of raw samples")
        run.log_metrics({"table1": {m: {**d["pooled"], "seed_spread": d["seed_spread"] or {}} for m, d in t1.items()},
                         "bootstrap": boot})
        for f in ("table1.json", "table1.csv", "violation_cdf.png", "violation_hist.png"):
            run.log_artifact(out / f)


if __name__ == "__main__":
    main()
