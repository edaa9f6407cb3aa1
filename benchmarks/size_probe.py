"""Compute on val (issue 35 item 4): today's model against smaller or shorter ones, three seeds of every arm.

A setting is a ResMLP width, optionally with the epochs: "384" (the params' epochs of the problem), "384x150".
Runs benchmarks/effect_probe.py once per cell (problem, setting, arm, seed) that --out does not hold yet, --jobs
processes at a time at 1 torch thread each (as the train stage trains two models at once), so a campaign longer
than a session resumes where it stopped: commit --out, rerun the same command. Then prints, per problem and arm,
each setting's three-seed mean and seeds of val mean V, q25 and feasible per mille, and its training time, and the
verdict of the rule in docs/decisions.md#model-width: a setting passes a problem when every arm's three-seed mean
q25 is at most the largest, and its mean feasible ratio at least the smallest, of the first setting's seeds.

    .venv/bin/python benchmarks/size_probe.py --problems tabletop twocar --settings 384 256 --out docs/probes/size.jsonl
    .venv/bin/python benchmarks/size_probe.py --problems tabletop --settings 384 384x150 --out docs/probes/size.jsonl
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


def setting_of(text: str, default_epochs: int) -> tuple[int, int]:
    """(width, epochs) of a setting "W" or "WxE"."""
    width, _, epochs = text.partition("x")
    return int(width), int(epochs) if epochs else default_epochs


def cells(problems, settings, arms, seeds, epochs_of):
    """Every (problem, width, epochs, arm, seed), seed-major: a stopped campaign has whole seeds of every setting.

    epochs_of: problem -> the params' epochs (a setting without its own)."""
    out = []
    for p, s, text, a in itertools.product(problems, seeds, settings, arms):
        out.append((p, *setting_of(text, epochs_of(p)), a, s))
    return out


def row_cell(r: dict) -> tuple:
    return r["problem"], r["width"], r["train"]["epochs"], r["variant"], r["seed"]


def done(out: Path) -> set:
    """The cells --out holds already."""
    if not out.exists():
        return set()
    return {row_cell(json.loads(line)) for line in out.read_text().splitlines() if line.strip()}


def run_cell(cell, *, out: Path, n_problems: int, n_samples: int) -> int:
    problem, width, epochs, arm, seed = cell
    cmd = [sys.executable, str(PROBE), "--problem", problem, "--variants", arm, "--seeds", str(seed)]
    cmd += ["--width", str(width), "--epochs", str(epochs), "--n-problems", str(n_problems)]
    cmd += ["--n-samples", str(n_samples), "--threads", "1", "--out", str(out)]
    log = out.with_suffix(f".{problem}-{width}x{epochs}-{arm}-{seed}.log")
    with open(log, "w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
    status = "done" if rc == 0 else f"FAILED ({rc}, see {log})"
    print(f"{status}: {problem} width {width} epochs {epochs} {arm} seed {seed}", flush=True)
    if rc == 0:
        log.unlink()
    return rc


def summary(rows: list[dict], baseline: str, epochs_of) -> str:
    """The table and each problem's verdict per setting (the rule in the module docstring)."""
    import pandas as pd

    df = pd.DataFrame(rows)
    df["feasible_pm"], df["epochs"] = df["feasible_permille"], [r["epochs"] for r in df["train"]]
    lines = []
    for problem, dp in df.groupby("problem", sort=False):
        label = lambda w, e, p=problem: f"{w}" if e == epochs_of(p) else f"{w}x{e}"  # noqa: E731
        dp = dp.assign(setting=[label(w, e) for w, e in zip(dp.width, dp.epochs)])
        lines += [f"\n{problem} (val, {dp.n.iloc[0]} samples a model; setting: width, or width x epochs)",
                  "| setting | arm | seeds | mean V | q25 | feasible ‰ | q25 per seed | feasible ‰ per seed | "
                  "train min a model |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for (setting, arm), g in dp.groupby(["setting", "variant"], sort=False):
            g = g.sort_values("seed")
            per = lambda c, f, g=g: " / ".join(f.format(v) for v in g[c])  # noqa: E731
            lines.append(
                f"| {setting} | {arm} | {len(g)} | {g['mean'].mean():.2f} | {g.q25.mean():.3f} | "
                f"{g.feasible_pm.mean():.1f} | {per('q25', '{:.3f}')} | {per('feasible_pm', '{:.0f}')} | "
                f"{g.train_s.mean() / 60:.1f} |"
            )
        base_label = label(*setting_of(baseline, epochs_of(problem)))
        base = dp[dp.setting == base_label]
        for setting in [x for x in dp.setting.unique() if x != base_label]:
            verdict = []
            for arm, g in dp[dp.setting == setting].groupby("variant", sort=False):
                b = base[base.variant == arm]
                if len(g) < 3 or len(b) < 3:
                    verdict.append(f"{arm}: {len(g)} of 3 seeds, baseline {len(b)} of 3")
                    continue
                ok_q = g.q25.mean() <= b.q25.max()
                ok_f = g.feasible_pm.mean() >= b.feasible_pm.min()
                verdict.append(f"{arm}: q25 {'ok' if ok_q else 'FAILS'}, feasible {'ok' if ok_f else 'FAILS'}")
            lines.append(f"{setting} against {base_label}: " + "; ".join(verdict))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=["tabletop", "twocar"])
    ap.add_argument("--settings", nargs="+", default=["384", "256"], help="W or WxE; the first is the baseline")
    ap.add_argument("--arms", nargs="+", default=list(ARMS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--n-problems", type=int, default=200, help="val problems (decisions.md: 200 x 5 samples)")
    ap.add_argument("--n-samples", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2, help="cells at once, each on 1 torch thread")
    ap.add_argument("--out", required=True, help="JSON lines, one per cell (effect_probe's rows); read to resume")
    ap.add_argument("--report", action="store_true", help="only print the table of what --out holds")
    args = ap.parse_args()
    from trajdiff.infra.runtime import load_params

    train = load_params().train  # the workspace's params.yaml: each problem's epochs
    epochs_of = lambda name: train.for_problem(name).epochs  # noqa: E731
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not args.report:
        todo = [c for c in cells(args.problems, args.settings, args.arms, args.seeds, epochs_of) if c not in done(out)]
        print(f"{len(todo)} cells to run, {args.jobs} at a time", flush=True)
        opts = dict(out=out, n_problems=args.n_problems, n_samples=args.n_samples)
        with ThreadPoolExecutor(args.jobs) as pool:
            failed = sum(rc != 0 for rc in pool.map(lambda c: run_cell(c, **opts), todo))
        if failed:
            print(f"{failed} cells failed; rerun the same command to retry them", flush=True)
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()] if out.exists() else []
    print(summary(rows, args.settings[0], epochs_of) if rows else "no rows yet")


if __name__ == "__main__":
    main()
