"""Model size on val (issue 35 item 4): today's width against smaller ones, three seeds of every trained arm.

Runs benchmarks/effect_probe.py once per cell (problem, width, arm, seed) that --out does not hold yet, --jobs
processes at a time at 1 torch thread each (as the train stage trains two models at once), so a campaign longer
than a session resumes where it stopped: commit --out, rerun the same command. Then prints, per problem and arm,
each width's three-seed mean and seed range of val mean V, q25 and feasible per mille, and its training time, and
the verdict of the rule in docs/decisions.md#model-width: a width passes a problem when every arm's three-seed
mean q25 is at most the largest, and its mean feasible ratio at least the smallest, of today's width's seeds.

    .venv/bin/python benchmarks/size_probe.py --problems tabletop twocar --widths 384 256 --out docs/probes/size.jsonl
    .venv/bin/python benchmarks/size_probe.py --out docs/probes/size.jsonl --report   # the table only
"""

import argparse
import itertools
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ARMS = ("vanilla", "constrained", "constrained_both")
PROBE = Path(__file__).with_name("effect_probe.py")


def cells(problems, widths, arms, seeds):
    """Every (problem, width, arm, seed), seed-major: a stopped campaign has whole seeds of every width."""
    return [(p, w, a, s) for p, s, w, a in itertools.product(problems, seeds, widths, arms)]


def done(out: Path) -> set:
    """The cells --out holds already."""
    if not out.exists():
        return set()
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    return {(r["problem"], r["width"], r["variant"], r["seed"]) for r in rows}


def run_cell(cell, *, out: Path, n_problems: int, n_samples: int) -> int:
    problem, width, arm, seed = cell
    cmd = [sys.executable, str(PROBE), "--problem", problem, "--variants", arm, "--seeds", str(seed)]
    cmd += ["--width", str(width), "--n-problems", str(n_problems), "--n-samples", str(n_samples)]
    cmd += ["--threads", "1", "--out", str(out)]
    log = out.with_suffix(f".{problem}-{width}-{arm}-{seed}.log")
    with open(log, "w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
    status = "done" if rc == 0 else f"FAILED ({rc}, see {log})"
    print(f"{status}: {problem} width {width} {arm} seed {seed}", flush=True)
    if rc == 0:
        log.unlink()
    return rc


def summary(rows: list[dict], baseline: int) -> str:
    """The table and each problem's verdict per width (the rule in the module docstring)."""
    import pandas as pd

    df = pd.DataFrame(rows)
    df["feasible_pm"] = df["feasible_permille"]
    lines = []
    for problem, dp in df.groupby("problem", sort=False):
        lines += [f"\n{problem} (val, {dp.n.iloc[0]} samples a model)", "| width | arm | seeds | mean V | q25 | "
                  "feasible ‰ | q25 per seed | feasible ‰ per seed | train min a model |", "|---|---|---|---|---|---|"
                  "---|---|---|"]  # fmt: skip
        for (w, arm), g in dp.groupby(["width", "variant"], sort=False):
            g = g.sort_values("seed")
            per = lambda c, f, g=g: " / ".join(f.format(v) for v in g[c])  # noqa: E731
            lines.append(
                f"| {w} | {arm} | {len(g)} | {g['mean'].mean():.2f} | {g.q25.mean():.3f} | "
                f"{g.feasible_pm.mean():.1f} | {per('q25', '{:.3f}')} | {per('feasible_pm', '{:.0f}')} | "
                f"{g.train_s.mean() / 60:.1f} |"
            )
        base = dp[dp.width == baseline]
        for w in [w for w in dp.width.unique() if w != baseline]:
            verdict = []
            for arm, g in dp[dp.width == w].groupby("variant", sort=False):
                b = base[base.variant == arm]
                if len(g) < 3 or len(b) < 3:
                    verdict.append(f"{arm}: {len(g)} of 3 seeds, baseline {len(b)} of 3")
                    continue
                ok_q = g.q25.mean() <= b.q25.max()
                ok_f = g.feasible_pm.mean() >= b.feasible_pm.min()
                verdict.append(f"{arm}: q25 {'ok' if ok_q else 'FAILS'}, feasible {'ok' if ok_f else 'FAILS'}")
            lines.append(f"width {w} against {baseline}: " + "; ".join(verdict))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=["tabletop", "twocar"])
    ap.add_argument("--widths", nargs="+", type=int, default=[384, 256], help="the first is today's (the baseline)")
    ap.add_argument("--arms", nargs="+", default=list(ARMS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--n-problems", type=int, default=200, help="val problems (decisions.md: 200 x 5 samples)")
    ap.add_argument("--n-samples", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2, help="cells at once, each on 1 torch thread")
    ap.add_argument("--out", required=True, help="JSON lines, one per cell (effect_probe's rows); read to resume")
    ap.add_argument("--report", action="store_true", help="only print the table of what --out holds")
    args = ap.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not args.report:
        todo = [c for c in cells(args.problems, args.widths, args.arms, args.seeds) if c not in done(out)]
        print(f"{len(todo)} cells to run, {args.jobs} at a time", flush=True)
        opts = dict(out=out, n_problems=args.n_problems, n_samples=args.n_samples)
        with ThreadPoolExecutor(args.jobs) as pool:
            failed = sum(rc != 0 for rc in pool.map(lambda c: run_cell(c, **opts), todo))
        if failed:
            print(f"{failed} cells failed; rerun the same command to retry them", flush=True)
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()] if out.exists() else []
    print(summary(rows, args.widths[0]) if rows else "no rows yet")


if __name__ == "__main__":
    main()
