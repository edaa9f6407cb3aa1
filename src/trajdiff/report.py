"""The report: paper-vs-ours Tables 1-2, the paper's claims checked against our numbers, and the figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .evaluate import ci_excludes_zero, ecdf, ordered_methods
from .io import new_figure, save_figure
from .problems import FEASIBLE_TOL

# The paper's Table 1 (raw-sample violation V; feasible ratio in per mille), spec §7.
PAPER_TABLE1 = {
    "tabletop": {"constrained": {"mean": 4.80, "std": 5.61, "q25": 0.04, "feasible_permille": 58.3},
                 "vanilla": {"mean": 4.73, "std": 5.73, "q25": 0.11, "feasible_permille": 8.5},
                 "uniform": {"mean": 32.20, "std": 3.73, "q25": 29.66, "feasible_permille": 0.0}},
    "twocar": {"constrained": {"mean": 2.72, "std": 20.30, "q25": 0.54, "feasible_permille": 0.4},
               "vanilla": {"mean": 10.99, "std": 35.59, "q25": 1.98, "feasible_permille": 0.0},
               "uniform": {"mean": 545.66, "std": 294.71, "q25": 353.96, "feasible_permille": 0.0}},
}
# The paper's Table 2 (seconds to a local optimum, SNOPT warm start; success rate not reported), spec §7.
PAPER_TABLE2 = {
    "tabletop": {"constrained": {"time_mean": 7.63, "time_std": 16.99, "time_q25": 1.06, "time_median": 1.36},
                 "vanilla": {"time_mean": 7.51, "time_std": 17.50, "time_q25": 0.73, "time_median": 1.37},
                 "uniform": {"time_mean": 31.65, "time_std": 24.55, "time_q25": 14.81, "time_median": 22.72}},
    "twocar": {"constrained": {"time_mean": 19.32, "time_std": 14.70, "time_q25": 8.99, "time_median": 15.33},
               "vanilla": {"time_mean": 18.82, "time_std": 14.33, "time_q25": 8.77, "time_median": 15.61},
               "uniform": {"time_mean": 46.17, "time_std": 20.63, "time_q25": 29.62, "time_median": 43.54}},
}
PROBLEM_LABELS = {"tabletop": "Tabletop", "twocar": "Two-car"}
METHOD_LABELS = {"constrained": "Constr. Diff.", "vanilla": "Diffusion", "uniform": "Uniform"}
METHOD_COLORS = {"constrained": "tab:blue", "vanilla": "tab:orange", "uniform": "tab:gray"}
CLAIMS = {"a": "constrained has a lower 25 %-quantile of V than vanilla",
          "b": "constrained has a higher feasible ratio than vanilla",
          "c": "both diffusion models warm-start faster (median time) than uniform",
          "d": "constrained and vanilla warm-start times are similar (medians within 25 %)"}
SIMILAR_TOL = 0.25   # claim (d): medians within 25 % of the smaller one
MIN_CONVERGED = 10   # fewer converged warm starts per method than this: claims (c), (d) inconclusive


def num(x, digits: int = 2) -> str:
    """A table cell: '—' for missing, scientific for tiny non-zero values."""
    if x is None or not np.isfinite(x):
        return "—"
    return f"{x:.1e}" if 0 < abs(x) < 0.5 * 10 ** -digits else f"{x:.{digits}f}"


def _pm(d: dict, mean: str, std: str) -> str:
    return f"{num(d.get(mean))} ± {num(d.get(std))}" if d else "—"


def markdown_table1(t1: dict, problems) -> str:
    """Table 1 in the paper's layout, our row above the paper's for each problem and method.

    Args:
        t1: {problem: {method: pooled stats}}; problems: the row order.
    Returns:
        a markdown table.
    """
    rows = ["| Problem | Method | Source | Mean(±STD) | 25%-Quantile | Feasible Ratio |", "|---|---|---|---|---|---|"]
    for p in problems:
        for m in ordered_methods(set(t1.get(p, {})) | set(PAPER_TABLE1.get(p, {}))):
            for src, d in (("ours", t1.get(p, {}).get(m)), ("paper", PAPER_TABLE1.get(p, {}).get(m))):
                d = d or {}
                fr = f"{num(d.get('feasible_permille'), 1)}‰" if d.get("feasible_permille") is not None else "—"
                rows.append(f"| {PROBLEM_LABELS.get(p, p)} | {METHOD_LABELS.get(m, m)} | {src} | "
                            f"{_pm(d, 'mean', 'std')} | {num(d.get('q25'))} | {fr} |")
    return "\n".join(rows)


def markdown_seeds_terms(summary: dict, problems) -> str:
    """Table 1 per model seed, and the mean of each violation term per method (what V is made of).

    Args:
        summary: {problem: {method: {"per_seed": {seed: stats}, "terms": {term: mean}}}}; problems: the order.
    Returns:
        markdown: one table of per-seed rows, one of term means, per problem.
    """
    out = []
    for p in problems:
        entries = {m: d for m, d in summary.get(p, {}).items() if d.get("per_seed")}
        if not entries:
            continue
        rows = [f"**{PROBLEM_LABELS.get(p, p)}**", "", "| Method | Seed | Mean(±STD) | 25%-Quantile | Median | Feasible Ratio |",
                "|---|---|---|---|---|---|"]
        for m in ordered_methods(entries):
            for seed, d in entries[m]["per_seed"].items():
                rows.append(f"| {METHOD_LABELS.get(m, m)} | {seed} | {_pm(d, 'mean', 'std')} | {num(d.get('q25'))} | "
                            f"{num(d.get('median'))} | {num(d.get('feasible_permille'), 1)}‰ |")
        terms = sorted({t for d in entries.values() for t in (d.get("terms") or {})})
        if terms:
            rows += ["", "| Method | " + " | ".join(f"mean V_{t}" for t in terms) + " |", "|---|" + "---|" * len(terms)]
            rows += [f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(num((entries[m].get("terms") or {}).get(t), 3)
                                                                    for t in terms) + " |" for m in ordered_methods(entries)]
        out.append("\n".join(rows))
    return "\n\n".join(out)


def markdown_table2(t2: dict, problems) -> str:
    """Table 2 (seconds, converged runs) in the paper's layout plus our success rate.

    Args:
        t2: {problem: {method: table2 stats}}; problems: the row order.
    Returns:
        a markdown table ('n/r': the paper does not report a success rate).
    """
    rows = ["| Problem | Method | Source | Mean(±STD) [s] | 25%-Quantile [s] | Median [s] | Converged |",
            "|---|---|---|---|---|---|---|"]
    for p in problems:
        for m in ordered_methods(set(t2.get(p, {})) | set(PAPER_TABLE2.get(p, {}))):
            ours, paper = t2.get(p, {}).get(m) or {}, PAPER_TABLE2.get(p, {}).get(m) or {}
            conv = f"{ours['n_converged']}/{ours['n']} ({num(100 * ours['converged_rate'], 0)} %)" if ours.get("n") else "—"
            for src, d, c in (("ours", ours, conv), ("paper", paper, "n/r")):
                rows.append(f"| {PROBLEM_LABELS.get(p, p)} | {METHOD_LABELS.get(m, m)} | {src} | "
                            f"{_pm(d, 'time_mean', 'time_std')} | {num(d.get('time_q25'))} | {num(d.get('time_median'))} | {c} |")
    return "\n".join(rows)


def _ci_text(b: dict, unit: str = "") -> str:
    return (f"Δ = {num(b['estimate'], 3)}{unit}, 95 % CI [{num(b['lo'], 3)}, {num(b['hi'], 3)}]{unit} over "
            f"{b['n_problems']} problems ({b['n_boot']} problem resamples), P({b['a']} better) = {num(b['p_a_better'])}")


def _directional(b: dict | None, better_negative: bool) -> str:
    """supported / not supported (CI on the wrong side) / inconclusive (CI covers 0)."""
    if not b or b.get("estimate") is None:
        return "inconclusive"
    if not ci_excludes_zero(b):
        return "inconclusive"
    return "supported" if (b["hi"] < 0) == better_negative else "not supported"


def claims(t1: dict, boot: dict, t2: dict, tboot: dict) -> dict:
    """The paper's claims (a)-(d) for one problem, each with a verdict and the numbers behind it.

    Args:
        t1: {method: pooled stats}; boot: {"q25": ..., "feasible_permille": ...} paired bootstraps;
        t2: {method: table2 stats} ({} without warm starts); tboot: time_bootstraps(...) results.
    Returns:
        {"a".."d": {"claim", "verdict" ('supported' | 'not supported' | 'inconclusive'), "text"}}.
    """
    c, v = t1.get("constrained", {}), t1.get("vanilla", {})
    out = {}
    b = boot.get("q25")
    out["a"] = (_directional(b, True), f"q25 of V: constrained {num(c.get('q25'), 3)} vs vanilla {num(v.get('q25'), 3)}; "
                + (_ci_text(b) if b else "no bootstrap"))
    b = boot.get("feasible_permille")
    text = (f"feasible ratio: constrained {num(c.get('feasible_permille'), 1)}‰ "
            f"vs vanilla {num(v.get('feasible_permille'), 1)}‰; ")
    text += _ci_text(b, "‰") if b else "no bootstrap"
    if b and b.get("lo") == b.get("hi") == 0:
        text += " (no feasible samples to compare)"
    out["b"] = (_directional(b, False), text)

    med = {m: (t2.get(m) or {}).get("time_median") for m in ("constrained", "vanilla", "uniform")}
    few = [m for m in med if (t2.get(m) or {}).get("n_converged", 0) < MIN_CONVERGED]
    few_text = f" — too few converged warm starts (< {MIN_CONVERGED}) for {', '.join(few)}" if few else ""
    medians = "median total time: " + ", ".join(f"{m} {num(med[m])} s" for m in med)
    if not t2:
        out["c"] = out["d"] = ("inconclusive", "no warm-start results")
    elif few:
        out["c"] = ("inconclusive", medians + few_text)
    else:
        bc, bv = tboot.get("constrained_vs_uniform"), tboot.get("vanilla_vs_uniform")
        verdicts = {_directional(bc, True), _directional(bv, True)}
        verdict = "supported" if verdicts == {"supported"} else "not supported" if "not supported" in verdicts else "inconclusive"
        out["c"] = (verdict, f"{medians}; constrained − uniform: {_ci_text(bc, ' s')}; vanilla − uniform: {_ci_text(bv, ' s')}")
    if not t2:
        pass
    elif set(few) & {"constrained", "vanilla"}:
        out["d"] = ("inconclusive", medians + few_text)
    else:
        lo_med = min(med["constrained"], med["vanilla"])
        rel = abs(med["constrained"] - med["vanilla"]) / lo_med
        b = tboot.get("constrained_vs_vanilla")
        ci_rel = max(abs(b["lo"]), abs(b["hi"])) / lo_med if b and b.get("lo") is not None else float("inf")
        verdict = "not supported" if rel > SIMILAR_TOL else "supported" if ci_rel <= SIMILAR_TOL else "inconclusive"
        text = (f"medians constrained {num(med['constrained'])} s vs vanilla {num(med['vanilla'])} s differ by "
                f"{num(100 * rel, 1)} % of the smaller (limit {SIMILAR_TOL:.0%}); the 95 % CI of the difference reaches "
                f"{num(100 * ci_rel, 1)} %" + ("" if b is None else f"; {_ci_text(b, ' s')}"))
        out["d"] = (verdict, text)
    return {k: {"claim": CLAIMS[k], "verdict": vd, "text": t} for k, (vd, t) in out.items()}


def markdown_claims(all_claims: dict) -> str:
    """The Claims section: an overview table, then each verdict with its numbers."""
    problems = list(all_claims)
    lines = ["| Claim | " + " | ".join(PROBLEM_LABELS.get(p, p) for p in problems) + " |",
             "|---|" + "---|" * len(problems)]
    for k, claim in CLAIMS.items():
        lines.append(f"| ({k}) {claim} | " + " | ".join(all_claims[p][k]["verdict"] for p in problems) + " |")
    for p in problems:
        lines += ["", f"**{PROBLEM_LABELS.get(p, p)}**", ""]
        lines += [f"- ({k}) *{c['claim']}* — **{c['verdict']}**. {c['text']}." for k, c in all_claims[p].items()]
    return "\n".join(lines)


# ---- figures ---------------------------------------------------------------------------------
def _ecdf_axis(ax, groups: dict, *, xlabel: str, floor: float) -> None:
    for m, v in groups.items():
        x, y = ecdf(v, floor=floor)
        ax.step(x, y, where="post", color=METHOD_COLORS.get(m), label=f"{METHOD_LABELS.get(m, m)} (n={len(x)})")
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("empirical CDF")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def violation_cdf_figure(samples: pd.DataFrame, path, *, title: str = "", floor: float = 1e-6) -> Path:
    """ECDF of V per method (log x, V clipped at floor), the feasibility threshold dashed."""
    fig = new_figure(figsize=(6, 4))
    ax = fig.subplots()
    groups = {m: samples.violation[samples.method == m].to_numpy() for m in ordered_methods(samples.method.unique())}
    _ecdf_axis(ax, groups, xlabel=f"constraint violation V (clipped at {floor:g})", floor=floor)
    ax.axvline(FEASIBLE_TOL, ls="--", color="k", lw=0.8)
    ax.set_title(title)
    return save_figure(fig, path)


def violation_hist_figure(samples: pd.DataFrame, path, *, title: str = "", floor: float = 1e-6, bins: int = 40) -> Path:
    """Histogram of log10 V per method (V clipped at floor)."""
    fig = new_figure(figsize=(6, 4))
    ax = fig.subplots()
    logv = np.log10(np.clip(samples.violation.to_numpy(float), floor, None))
    edges = np.linspace(np.nanmin(logv), np.nanmax(logv) + 1e-9, bins + 1)
    for m in ordered_methods(samples.method.unique()):
        ax.hist(logv[(samples.method == m).to_numpy()], bins=edges, histtype="step", lw=1.5,
                color=METHOD_COLORS.get(m), label=METHOD_LABELS.get(m, m))
    ax.axvline(np.log10(FEASIBLE_TOL), ls="--", color="k", lw=0.8)
    ax.set_xlabel(f"log10 V (clipped at {floor:g})")
    ax.set_ylabel("samples")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def solve_time_cdf_figure(warm: pd.DataFrame, path, *, title: str = "") -> Path:
    """ECDF of the total warm-start time of converged runs per method (log x)."""
    fig = new_figure(figsize=(6, 4))
    ax = fig.subplots()
    ok = warm[warm.converged.astype(bool)]
    groups = {m: ok.total_time_s[ok.method == m].to_numpy() for m in ordered_methods(warm.method.unique())}
    _ecdf_axis(ax, groups, xlabel="sampling + solve time of converged runs [s]", floor=1e-4)
    ax.set_title(title)
    return save_figure(fig, path)


def samples_figure(problem, samples: pd.DataFrame, p_by_id: dict, path, *, seed: int = 0, n_setups: int = 3) -> Path:
    """The paper's Figs. 7-8: rows constrained / vanilla, columns the first test set-ups, all samples of one seed.

    Args:
        problem: the Problem (its plot draws the instance and trajectories); samples: rows with x;
        p_by_id: {problem_id: p}; seed: the model seed shown; n_setups: columns.
    Returns:
        the written PNG path. Tabletop samples are blue when feasible, grey otherwise; two-car samples
        use the problem's car colours, the feasible count is in each title.
    """
    rows = [m for m in ("constrained", "vanilla") if m in set(samples.method)]
    s = samples[samples.method.isin(rows) & (samples.model_seed == seed)]
    common = set.intersection(*(set(s.problem_id[s.method == m]) for m in rows)) if rows else set()
    ids = sorted(common & set(p_by_id))[:n_setups]
    fig = new_figure(figsize=(4 * max(len(ids), 1), 4 * max(len(rows), 1)))
    axes = np.atleast_2d(fig.subplots(max(len(rows), 1), max(len(ids), 1), squeeze=False))
    for i, m in enumerate(rows):
        for j, pid in enumerate(ids):
            g = s[(s.method == m) & (s.problem_id == pid)]
            xs, feas = np.stack(g.x.to_numpy()), (g.violation < FEASIBLE_TOL).to_numpy()
            kw = {"colors": ["tab:blue" if f else "0.55" for f in feas]} if problem.name == "tabletop" else {}
            problem.plot(axes[i, j], p_by_id[pid], xs, **kw)
            axes[i, j].set_title(f"{METHOD_LABELS.get(m, m)} · set-up {j + 1} (id {pid}) · "
                                 f"{int(feas.sum())}/{len(feas)} feasible", fontsize=9)
    return save_figure(fig, path)


def gt_curves_figure(curves: dict, path) -> Path:
    """Both problems' ground-truth violation curves side by side (paper Fig. 4): mean V, 2.5-97.5 % band, log y."""
    fig = new_figure(figsize=(6 * max(len(curves), 1), 4))
    axes = np.atleast_1d(fig.subplots(1, max(len(curves), 1), squeeze=False)[0])
    for ax, (name, c) in zip(axes, curves.items()):
        ax.fill_between(c.t, c.q025.clip(lower=1e-6), c.q975.clip(lower=1e-6), alpha=0.3, label="2.5-97.5 % of V")
        ax.plot(c.t, c["mean"].clip(lower=1e-6), lw=1.5, label="mean V")
        ax.set_yscale("log")
        ax.set_xlabel("diffusion step k")
        ax.set_ylabel("ground-truth violation V")
        ax.set_title(PROBLEM_LABELS.get(name, name))
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def render_markdown(summary: dict, all_claims: dict, *, problems, figures: dict, solver: str = "") -> str:
    """reports/report.md from the summary, the claims and the figure paths (relative to reports/).

    Args:
        summary: {problem: {method: {"table1", "table2"}}, "profile", ...}; all_claims: {problem: claims(...)};
        problems: the order; figures: {caption: relative path}; solver: the NLP solver used for Table 2.
    Returns:
        the markdown text.
    """
    t1 = {p: {m: d["table1"] for m, d in summary[p].items() if d.get("table1")} for p in problems}
    t2 = {p: {m: d["table2"] for m, d in summary[p].items() if d.get("table2")} for p in problems}
    out = [f"# trajdiff report — profile `{summary['profile']}`", "",
           "Reproduction of *Aligning Diffusion Model with Problem Constraints for Trajectory Optimization*. "
           "Each of our rows sits above the paper's row (spec §7).", "",
           "## Table 1 — constraint violation of raw samples", "",
           "Pooled over all model seeds and unseen test problems; feasible means V < 1e-3.", "",
           markdown_table1(t1, problems), "",
           "### Per model seed, and what the violation is made of", "",
           "Seed-to-seed spread is as large as the effect at laptop scale (spec §5b), so each seed is shown.", "",
           markdown_seeds_terms(summary, problems), "",
           "## Table 2 — warm-start time to a local optimum", "",
           f"Time = sampling time per sample + solver wall time, statistics over converged runs (ours: "
           f"{solver or 'our solver'}; paper: SNOPT, so absolute seconds are not comparable).", "",
           markdown_table2(t2, problems), "", "## Claims", "",
           "A directional claim is *supported* only if the 95 % problem-bootstrap CI of the difference excludes 0; "
           "*inconclusive* when the CI covers 0 or there is too little data.", "", markdown_claims(all_claims), "",
           "## Figures", ""]
    out += [f"### {cap}\n\n![{cap}]({rel})\n" for cap, rel in figures.items()]
    return "\n".join(out)
