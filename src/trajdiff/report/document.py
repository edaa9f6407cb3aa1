"""The report's text: paper-vs-ours Tables 1-2, the claims section (claims), val numbers."""

from __future__ import annotations

from trajdiff import arms
from trajdiff.evaluation.figures import problem_label
from trajdiff.problems import PROBLEMS
from trajdiff.report.claims import ci_text, extra_text, markdown_claims, num
from trajdiff.report.table3 import table3_section


def paper_table(problem: str, which: int) -> dict:
    """The paper's Table 1 or 2 numbers of a problem ({method: {stat: value}}; {} if none), from its class."""
    cls = PROBLEMS.get(problem)
    return (getattr(cls, f"paper_table{which}", None) or {}) if cls else {}


def _pm(d: dict, mean: str, std: str, digits: int = 2) -> str:
    return f"{num(d.get(mean), digits)} ± {num(d.get(std), digits)}" if d else "—"


def markdown_table1(t1: dict, problems) -> str:
    """Table 1 in the paper's layout, our row above the paper's for each problem and method.

    Args:
        t1: {problem: {method: pooled stats}}; problems: the row order.
    Returns:
        a markdown table.
    """
    rows = ["| Problem | Method | Source | Mean(±STD) | 25%-Quantile | Feasible Ratio |", "|---|---|---|---|---|---|"]
    for p in problems:
        for m in arms.ordered(set(t1.get(p, {})) | set(paper_table(p, 1))):
            for src, d in (("ours", t1.get(p, {}).get(m)), ("paper", paper_table(p, 1).get(m))):
                d = d or {}
                fr = f"{num(d.get('feasible_permille'), 1)}‰" if d.get("feasible_permille") is not None else "—"
                rows.append(
                    f"| {problem_label(p)} | {arms.label(m)} | {src} | "
                    f"{_pm(d, 'mean', 'std')} | {num(d.get('q25'))} | {fr} |"
                )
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
        rows = [
            f"**{problem_label(p)}**",
            "",
            "| Method | Seed | Mean(±STD) | 25%-Quantile | Median | Feasible Ratio |",
            "|---|---|---|---|---|---|",
        ]
        for m in arms.ordered(entries):
            for seed, d in entries[m]["per_seed"].items():
                rows.append(
                    f"| {arms.label(m)} | {seed} | {_pm(d, 'mean', 'std')} | {num(d.get('q25'))} | "
                    f"{num(d.get('median'))} | {num(d.get('feasible_permille'), 1)}‰ |"
                )
        terms = sorted({t for d in entries.values() for t in (d.get("terms") or {})})
        if terms:
            rows += ["", "| Method | " + " | ".join(f"mean V_{t}" for t in terms) + " |", "|---|" + "---|" * len(terms)]
            rows += [
                f"| {arms.label(m)} | "
                + " | ".join(num((entries[m].get("terms") or {}).get(t), 3) for t in terms)
                + " |"
                for m in arms.ordered(entries)
            ]
        out.append("\n".join(rows))
    return "\n\n".join(out)


def markdown_table2(t2: dict, problems) -> str:
    """Table 2 (seconds, converged runs) in the paper's layout plus our success rate.

    Args:
        t2: {problem: {method: table2 stats}}; problems: the row order.
    Returns:
        a markdown table ('n/r': the paper does not report a success rate).
    """
    rows = [
        "| Problem | Method | Source | Mean(±STD) [s] | 25%-Quantile [s] | Median [s] | Converged |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in problems:
        for m in arms.ordered(set(t2.get(p, {})) | set(paper_table(p, 2))):
            ours, paper = t2.get(p, {}).get(m) or {}, paper_table(p, 2).get(m) or {}
            conv = (
                f"{ours['n_converged']}/{ours['n']} ({num(100 * ours['converged_rate'], 0)} %)"
                if ours.get("n")
                else "—"
            )
            # Ours to 0.1 ms (the arms differ by milliseconds); the paper's as it prints them.
            for src, d, c, dg in (("ours", ours, conv, 4), ("paper", paper, "n/r", 2)):
                rows.append(
                    f"| {problem_label(p)} | {arms.label(m)} | {src} | "
                    f"{_pm(d, 'time_mean', 'time_std', dg)} | {num(d.get('time_q25'), dg)} | "
                    f"{num(d.get('time_median'), dg)} | {c} |"
                )
    return "\n".join(rows)


def markdown_table2_parts(t2: dict, problems) -> str:
    """Table 2 taken apart (ours only): sampling, solve, iterations, convergence, objective vs the best known.

    Args:
        t2: {problem: {method: table2 stats}}; problems: the row order.
    Returns:
        a markdown table; times are medians over converged runs.
    """
    rows = [
        "| Problem | Method | Sampling / sample [ms] | Solve wall [s] | Iterations | Converged | "
        "Objective / best known − 1 (mean) | At best known |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in problems:
        for m, d in t2.get(p, {}).items():
            ms = None if d.get("sample_median") is None else 1000 * d["sample_median"]
            rows.append(
                f"| {problem_label(p)} | {arms.label(m)} | {num(ms)} | {num(d.get('solve_median'), 3)} | "
                f"{num(d.get('iterations_median'), 0)} | {num(100 * (d.get('converged_rate') or 0), 1)} % | "
                f"{num(d.get('rel_objective_mean'), 4)} | {num(100 * (d.get('best_known_rate') or 0), 1)} % |"
            )
    return "\n".join(rows)


def markdown_candidates(cands: dict, problems) -> str:
    """What a user gets from k candidates solved in parallel (evaluate.candidate_batches), per problem.

    Args:
        cands: {problem: {method: {"<k>": stats}}}; problems: the row order.
    Returns:
        a markdown table, one row per problem, method and k.
    """
    rows = [
        "| Problem | Method | k | Any converged | Time to first converged, median [s] | "
        "Best objective / best known − 1 (mean) | Best known reached |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in problems:
        for m, by_k in cands.get(p, {}).items():
            for k, d in by_k.items():
                rows.append(
                    f"| {problem_label(p)} | {arms.label(m)} | {k} | "
                    f"{num(100 * (d.get('any_converged_rate') or 0), 1)} % | {num(d.get('time_to_first_median'), 3)} | "
                    f"{num(d.get('best_rel_objective_mean'), 4)} | {num(100 * (d.get('at_best_rate') or 0), 1)} % |"
                )
    return "\n".join(rows)


def markdown_val(val: dict, problems) -> str:
    """How the recipe was decided: Table 1 on the val problems, with the two-level intervals.

    Args:
        val: {problem: tables/val/<problem>/table1.json contents}; problems: the order.
    Returns:
        markdown: one table of pooled val statistics and one line of intervals per problem.
    """
    rows = ["| Problem | Method | Mean(±STD) | 25%-Quantile | Feasible Ratio | n |", "|---|---|---|---|---|---|"]
    lines = []
    for p in problems:
        t = val.get(p)
        if not t:
            continue
        for m in arms.ordered(t["table1"]):
            d = t["table1"][m]["pooled"]
            rows.append(
                f"| {problem_label(p)} | {arms.label(m)} | {_pm(d, 'mean', 'std')} | "
                f"{num(d.get('q25'))} | {num(d.get('feasible_permille'), 1)}‰ | {d.get('n')} |"
            )
        for stat, unit in (("q25", ""), ("feasible_permille", "‰")):
            b = t["bootstrap"].get(stat)
            if b:
                lines.append(
                    f"- {problem_label(p)}, {stat}: {ci_text(b, unit)}"
                    + extra_text(None, t.get("seed_pairs", {}).get(stat))
                    + "."
                )
    return "\n".join(rows + [""] + lines)


def render_markdown(
    summary: dict, all_claims: dict, *, problems, figures: dict, solver: str = "", extra: str = ""
) -> str:
    """reports/report.md from the summary, the claims and the figure paths (relative to reports/).

    Args:
        summary: {problem: {method: {"table1", "table2"}}, "profile", ...}; all_claims: {problem: claims(...)};
        problems: the order; figures: {caption: relative path}; solver: the NLP solver used for Table 2;
        extra: markdown sections placed after the claims (the sampling-time arms).
    Returns:
        the markdown text.
    """
    out = [
        f"# trajdiff report — profile `{summary['profile']}`",
        "",
        "Reproduction of *Aligning Diffusion Model with Problem Constraints for Trajectory Optimization*. "
        "Each of our rows sits above the paper's row (spec §7).",
        "",
        *_table1_section(summary, problems),
        *_table2_section(summary, problems, solver),
        *table3_section(problems),
        *_claims_section(all_claims, extra),
        *_val_section(summary, problems),
        "## Figures",
        "",
    ]
    out += [f"### {cap}\n\n![{cap}]({rel})\n" for cap, rel in figures.items()]
    return "\n".join(out)


def _table1_section(summary: dict, problems) -> list[str]:
    t1 = {p: {m: d["table1"] for m, d in summary[p].items() if d.get("table1")} for p in problems}
    return [
        "## Table 1 — constraint violation of raw samples",
        "",
        "Pooled over all model seeds and unseen test problems; feasible means V < 1e-3.",
        "",
        markdown_table1(t1, problems),
        "",
        "### Per model seed, and what the violation is made of",
        "",
        "Seed-to-seed spread is as large as the effect at laptop scale (spec §5b), so each seed is shown.",
        "",
        markdown_seeds_terms(summary, problems),
        "",
    ]


def _table2_section(summary: dict, problems, solver: str) -> list[str]:
    t2 = {p: {m: d["table2"] for m, d in summary[p].items() if d.get("table2")} for p in problems}
    return [
        "## Table 2 — warm-start time to a local optimum",
        "",
        f"Time = sampling time per sample + solver wall time, statistics over converged runs (ours: "
        f"{solver or 'our solver'}; paper: SNOPT, so absolute seconds are not comparable).",
        "",
        markdown_table2(t2, problems),
        "",
        "### Table 2 taken apart",
        "",
        "Medians over converged runs; the solves of all methods ran interleaved in one seeded random order "
        "(`solve_order` in warmstart.parquet), so drift in the machine's load is shared by every method.",
        "",
        markdown_table2_parts(t2, problems),
        "",
        "### A batch of k candidates per problem, solved in parallel",
        "",
        "Per problem and model seed: time to the first converged candidate (k × sampling time per sample + the "
        "shortest converged solve) and the best objective among the k.",
        "",
        markdown_candidates({p: summary.get("candidates", {}).get(p, {}) for p in problems}, problems),
        "",
    ]


def _claims_section(all_claims: dict, extra: str) -> list[str]:
    return [
        "## Claims",
        "",
        "A directional claim is *supported* only if the 95 % CI of the two-level paired bootstrap (model seeds "
        "with replacement, then problems, the same problems for both methods) excludes 0; *inconclusive* when "
        "it covers 0 or there is too little data. The problem-only interval (*given these trained models*) "
        "and the number of seed pairs that favour constrained are quoted beside it.",
        "",
        markdown_claims(all_claims),
        "",
        *([extra, ""] if extra else []),
    ]


def _val_section(summary: dict, problems) -> list[str]:
    return [
        "## How the recipe was decided: the validation numbers",
        "",
        "Every recipe choice is judged on val problems (instances disjoint from train and test); the test "
        "numbers above are reported once, never used to choose. `docs/decisions.md` lists the sweeps behind "
        "each param; this run's val numbers:",
        "",
        markdown_val(summary.get("val", {}), problems),
        "",
    ]
