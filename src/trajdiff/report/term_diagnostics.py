"""The report's training diagnostics: where in k each constraint term acts, from metrics/train/<problem>/*_diag.csv."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from trajdiff.arms import ARMS, ordered
from trajdiff.diffusion.diagnostics import bucket_labels, draw_diagnostics

TAIL = 0.25  # the table's means are over the last quarter of a run's diagnostic rows


def read_diag(path: Path) -> list[dict]:
    """The rows of a _diag.csv (floats; an empty list for a missing file or one with its header only)."""
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def tail_means(rows: list[dict], keys) -> dict[str, float]:
    """Means of `keys` over the last TAIL of the rows (NaN entries skipped; NaN where none is left)."""
    tail = rows[-max(math.ceil(TAIL * len(rows)), 1) :] if rows else []
    out = {}
    for k in keys:
        vals = [r[k] for r in tail if k in r and math.isfinite(r[k])]
        out[k] = sum(vals) / len(vals) if vals else math.nan
    return out


def term_arms(variants) -> list[str]:
    """The trained arms with a constraint term (the paper's or the x0-estimate term), in the tables' order."""
    return [a for a in ordered(variants) if ARMS[a].violation_term or ARMS[a].x0_term]


def diagnostics_section(problems, variants, seeds, figdir: Path, metrics: Path = Path("metrics/train")):
    """The report's diagnostics: a markdown table (per problem and term arm, the seeds' last-quarter means per
    bucket of V/mu_GT and |grad term| / |grad L_diff|) and one figure of the first seed's runs.

    Returns:
        (markdown lines, {caption: figure path}); ([], {}) when no run wrote diagnostics.
    """
    labels = bucket_labels()
    keys = [f"{s}_{b}" for s in ("ratio", "g_ratio") for b in labels] + ["g_ratio"]
    lines, runs = [], []
    for p in problems:
        for arm in term_arms(variants):
            per_seed = [read_diag(metrics / p / f"{arm}-{s}_diag.csv") for s in seeds]
            per_seed = [r for r in per_seed if r]
            if not per_seed:
                continue
            runs.append((p, arm, per_seed[0]))
            means = [tail_means(r, keys) for r in per_seed]
            m = {k: sum(x[k] for x in means) / len(means) for k in keys}
            ratio = " / ".join(f"{m[f'ratio_{b}']:.2f}" for b in labels)
            grad = " / ".join(f"{m[f'g_ratio_{b}']:.3f}" for b in labels)
            lines.append(f"| {p} | {arm} | {len(per_seed)} | {ratio} | {grad} | {m['g_ratio']:.3f} |")
    if not runs:
        return [], {}
    head = [
        "## Where the constraint term acts",
        "",
        "Training diagnostics of each arm with a constraint term (`diffusion/diagnostics.py`), by diffusion-step "
        f"bucket ({', '.join(labels)}): the term's V / μ_GT (for constrained_x0: w · V(x̂0) / s; for an arm with both "
        "terms: the paper's) and the norm of its gradient against L_diff's, means over the last quarter of training "
        "and over the seeds.",
        "",
        "| problem | arm | seeds | V / μ_GT by bucket | grad term / grad L_diff by bucket | all steps |",
        "|---|---|---|---|---|---|",
    ]
    from trajdiff.infra.io import new_figure, save_figure

    fig = new_figure(figsize=(11, 2.8 * len(runs)))
    for sub, (p, arm, rows) in zip(fig.subfigures(len(runs), 1, squeeze=False)[:, 0], runs):
        draw_diagnostics(sub, rows, title=f"{p} {arm} (seed {seeds[0]})")
    path = save_figure(fig, figdir / "term_diagnostics.png")
    return head + lines + [""], {"Where the constraint term acts (training diagnostics, first seed)": path}
