"""Do two runs' reports agree? Table 1's seed-aware differences of two reports/summary.json, side by side.

For issue 25's "the report's numbers from two machines agree within their seed-aware intervals": per problem and
statistic (q25 and feasible permille of constrained - vanilla, the two-level paired bootstrap of each run), the two
estimates with their 95 % intervals and whether the intervals overlap; then each arm's pooled Table 1 numbers.

    .venv/bin/python benchmarks/compare_runs.py old_summary.json reports/summary.json --names AMX AVX2
    git show e627565:reports/summary.json > /tmp/amx.json   # a committed run's summary
"""

import argparse
import json
from pathlib import Path


def interval(b: dict) -> str:
    return f"{b['estimate']:+.3f} [{b['lo']:+.3f}, {b['hi']:+.3f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("summaries", nargs=2, type=Path, help="two reports/summary.json files")
    ap.add_argument("--names", nargs=2, default=["first", "second"])
    args = ap.parse_args()
    runs = [json.loads(p.read_text(encoding="utf-8")) for p in args.summaries]
    a, b = args.names
    for run, name in zip(runs, args.names):
        print(f"# {name}: profile {run.get('profile')}, machine {run.get('machine', {}).get('machine.cpu', '?')}")
    print(f"| problem | Δ constrained − vanilla | {a} | {b} | intervals overlap |\n|---|---|---|---|---|")
    for p in [p for p in runs[0]["bootstrap"] if p in runs[1]["bootstrap"]]:
        for stat in ("q25", "feasible_permille"):
            x, y = (r["bootstrap"][p][stat] for r in runs)
            overlap = x["lo"] <= y["hi"] and y["lo"] <= x["hi"]
            print(f"| {p} | {stat} | {interval(x)} | {interval(y)} | {'yes' if overlap else 'NO'} |")
    print(f"\n| problem | arm | mean V {a} / {b} | q25 | feasible ‰ |\n|---|---|---|---|---|")
    for p in [p for p in runs[0]["claims"] if p in runs[1]["claims"]]:
        for arm in [m for m in runs[0][p] if m in runs[1][p]]:
            t = [(r[p][arm].get("table1") or {}) for r in runs]
            if not all(t):
                continue
            cells = [" / ".join(f"{d[k]:.3f}" for d in t) for k in ("mean", "q25", "feasible_permille")]
            print(f"| {p} | {arm} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
