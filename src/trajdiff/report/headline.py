"""The README's headline tables (Tables 1-3, the projection), from reports/summary.json and Table 3's outputs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from trajdiff import arms
from trajdiff.arms import BASELINE, PRIMARY, REFINED_BASELINE, REFINED_PRIMARY
from trajdiff.infra.io import rewrite_generated
from trajdiff.infra.logs import setup_logging
from trajdiff.report.document import paper_table
from trajdiff.report.table3 import load_table3, ms, pct

START, END = "<!-- headline:start -->", "<!-- headline:end -->"
# The rows: the paper's two models and every baseline (uniform guesses, retrieval), then the projection of each;
# a row is printed when the summary has the arm.
PAPER_ARMS = (*PRIMARY, *arms.baselines())
PROJ_ARMS = tuple(arms.refined(a).name for a in PAPER_ARMS)


def _f(x, digits: int = 2, sign: bool = False, scale: float = 1.0) -> str:
    """x * scale with fixed decimals ('—' when missing); sign=True prints a leading + for positive values."""
    if x is None:
        return "—"
    return f"{x * scale:+.{digits}f}" if sign else f"{x * scale:.{digits}f}"


def _ci(b: dict | None, digits: int, scale: float = 1.0) -> str:
    """'Δ [lo, hi]' of a bootstrap entry (estimate, lo, hi), each times scale; '—' when missing."""
    if not b:
        return "—"
    est, lo, hi = (_f(b[k], digits, sign=True, scale=scale) for k in ("estimate", "lo", "hi"))
    return f"{est} [{lo}, {hi}]"


def _paper(problem: str, which: int, arm: str, keys: tuple[str, ...], digits: int) -> str:
    """The paper's number(s) in parentheses ('a ± b' for two keys), or '' when the paper has none."""
    d = paper_table(problem, which).get(arm, {})
    return f" ({' ± '.join(_f(d[k], digits) for k in keys)})" if all(k in d for k in keys) else ""


def _table1(summary: dict, problems: list[str]) -> list[str]:
    rows = ["| test | arm | mean V ± std (paper) | V q25 (paper) | feasible ‰ (paper) |", "|---|---|---|---|---|"]
    for p in problems:
        for a in [a for a in PAPER_ARMS if a in summary[p]]:
            t = summary[p][a]["table1"] or {}
            rows.append(
                f"| {p} | {a} | {_f(t.get('mean'))} ± {_f(t.get('std'))}{_paper(p, 1, a, ('mean', 'std'), 2)} | "
                f"{_f(t.get('q25'), 3)}{_paper(p, 1, a, ('q25',), 2)} | "
                f"{_f(t.get('feasible_permille'), 1)}{_paper(p, 1, a, ('feasible_permille',), 1)} |"
            )
        b, pairs = summary["bootstrap"][p], summary["seed_pairs"][p]
        wins = {k: f", {pairs[k]['wins']}/{pairs[k]['pairs']} seed pairs" for k in ("q25", "feasible_permille")}
        rows.append(
            f"| {p} | Δ constrained − vanilla, 95 % CI | | {_ci(b['q25'], 2)}{wins['q25']} | "
            f"{_ci(b['feasible_permille'], 1)}{wins['feasible_permille']} |"
        )
    return rows


def _table2(summary: dict, problems: list[str]) -> list[str]:
    rows = [
        "| test | arm | median total s (paper) | mean ± std s (paper) | converged | Δ median vs uniform, 95 % CI |",
        "|---|---|---|---|---|---|",
    ]
    for p in problems:
        boot = summary["bootstrap"][p]["time_median"]
        for a in [a for a in PAPER_ARMS if a in summary[p]]:
            t = summary[p][a]["table2"] or {}
            ci = "" if a == BASELINE else _ci(boot.get(f"{a}_vs_{BASELINE}"), 4)
            rows.append(
                f"| {p} | {a} | {_f(t.get('time_median'), 4)}{_paper(p, 2, a, ('time_median',), 2)} | "
                f"{_f(t.get('time_mean'), 4)} ± {_f(t.get('time_std'), 4)}"
                f"{_paper(p, 2, a, ('time_mean', 'time_std'), 2)} | {_f(t.get('converged_rate'), 1, scale=100)} % "
                f"| {ci} |"
            )
        for b in [b for b in arms.baselines() if b != BASELINE and f"{PRIMARY[0]}_vs_{b}" in boot]:
            rows.append(f"| {p} | Δ {PRIMARY[0]} − {b}, 95 % CI | {_ci(boot[f'{PRIMARY[0]}_vs_{b}'], 4)} | | | |")
    return rows


def _projection(summary: dict, problems: list[str]) -> list[str]:
    rows = [
        "| test | arm | feasible ‰ before any solve | median t_f gap of feasible samples | projection ms per sample "
        "(× the sampling) | warm start: median total s | reaches the best known |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in problems:
        s = summary["sampling"][p]
        for a in [a for a in PROJ_ARMS if a in summary[p]]:
            obj, cost, t2 = s["objective"].get(a, {}), s["cost"].get(a, {}), summary[p][a]["table2"] or {}
            ratio = cost.get("extra_cost_ratio")
            rows.append(
                f"| {p} | {a} | {_f((s['table1'].get(a) or {}).get('feasible_permille'), 1)} | "
                f"{_f(obj.get('rel_objective_median'), 2, scale=100)} % | "
                f"{_f(cost.get('extra_time_per_sample_s'), 2, scale=1e3)}{'' if ratio is None else f' ({ratio:.3f})'} "
                f"| {_f(t2.get('time_median'), 4)} | {_f(t2.get('best_known_rate'), 1, scale=100)} % |"
            )
        a = REFINED_PRIMARY[0]
        others = [b for b in PROJ_ARMS if b != REFINED_BASELINE and b not in REFINED_PRIMARY]
        for b in [REFINED_BASELINE] + [b for b in others if f"{a}_vs_{b}" in s["refined"]]:
            ref = s["refined"].get(f"{a}_vs_{b}", {})
            rows.append(
                f"| {p} | Δ {a} − {b}, 95 % CI | {_ci(ref.get('feasible_permille'), 1)} | "
                f"{_ci(ref.get('rel_objective_median'), 2, 100)} % | | | |"
            )
    return rows


def _table3(table3: dict, problems: list[str]) -> list[str]:
    """Table 3 (time to solution) in one row per arm and a column pair per problem whose stage ran; [] if none.

    table3: {problem: the time_to_solution stage's headline} (report.table3.load_table3)."""
    t3 = {p: table3[p] for p in problems if p in table3}
    if not t3:
        return []
    machine = next(iter(t3.values())).get("machine", {})
    metric_arms = [a for h in t3.values() for a, v in h.items() if isinstance(v, dict) and "t_within_1pct_s" in v]
    rows = [
        "| test arm | " + " | ".join(f"{p}: first feasible / within 1 % ms | {p}: gap at 50 ms" for p in t3) + " |",
        "|---|" + "---|---|" * len(t3),
    ]
    for a in arms.ordered(set(metric_arms)):
        cells = [
            f"{ms(h[a]['t_first_feasible_s'])} / {ms(h[a]['t_within_1pct_s'])} | {pct(h[a]['gap_at_50ms'])}"
            if a in h
            else "— | —"
            for h in t3.values()
        ]
        rows.append(f"| {a} | " + " | ".join(cells) + " |")
    ratios = []
    for h in t3.values():
        r = h.get("ratio_within_1pct") or {}
        ci = f" [{_f(r.get('lo'))}, {_f(r.get('hi'))}]" if r.get("lo") is not None else ""
        est = f"{h['best_learned']} / {h['best_baseline']}: {_f(r.get('estimate'))}×{ci}"
        est = est if r.get("estimate") is not None else "—"
        ratios += [est, ""]
    rows.append("| best learned / best baseline, within 1 %, 95 % CI | " + " | ".join(ratios) + " |")
    return [
        "**Table 3: time to solution, one instance at a time** (beyond the paper: the model preloaded, k candidates "
        "drawn for the instance alone and solved in parallel; medians over test instances pooled over seeds; gap to "
        f"the best known objective; rendered from `tables/test/<problem>/time_to_solution.json`, measured on "
        f"{machine.get('machine.cpu', '?')} ({machine.get('machine.isa', '?')}, {machine.get('machine.cores', '?')} "
        "cores)).",
        "",
        *rows,
        "",
    ]


def _claims(summary: dict, problems: list[str]) -> list[str]:
    """The verdicts of the paper's claims (a)-(d) and the projection's (e)-(g), one row a claim."""
    verdicts = {p: {**summary["claims"][p], **summary["sampling"][p]["claims"]} for p in problems}
    rows = ["| claim (test) | " + " | ".join(problems) + " |", "|---|" + "---|" * len(problems)]
    for k in sorted(set().union(*verdicts.values())):
        cells = [next(verdicts[p][k]["claim"] for p in problems if k in verdicts[p])]
        rows.append(f"| ({k}) " + " | ".join(cells + [verdicts[p].get(k, {}).get("verdict", "—") for p in problems]))
    return rows


def render_headline(summary: dict, table3: dict | None = None) -> str:
    """The headline block of the README and of reports/report.md, markers included.

    Args:
        summary: reports/summary.json as a dict (the report stage's output).
        table3: {problem: the time_to_solution stage's headline}; None: summary's "table3" (if any).
    Returns:
        markdown from START to END: Table 1, Table 2, the terminal projection, Table 3 (where summary has
        "table3") and the claims' verdicts.
    """
    problems = list(summary["claims"])
    lines = [
        START,
        f"Profile `{summary['profile']}`, **test** split; rendered from `reports/summary.json` (`make readme`).",
        "",
        "**Table 1: constraint violation V of raw samples** (pooled over seeds and problems; feasible: V < 1e-3).",
        "",
        *_table1(summary, problems),
        "",
        "**Table 2: warm-start time to a local optimum** (sampling per sample + IPOPT wall time, converged solves; "
        "the paper's seconds are SNOPT's on other hardware).",
        "",
        *_table2(summary, problems),
        "",
        "**Beyond the paper: terminal projection of each sample before any solve** (t_f gap: t_f / best known − 1).",
        "",
        *_projection(summary, problems),
        "",
        *_table3(summary.get("table3", {}) if table3 is None else table3, problems),
        "**The claims**, judged with the two-level paired bootstrap (model seeds, then problems; `reports/report.md`):",
        "",
        *_claims(summary, problems),
        END,
    ]
    return "\n".join(lines)


def replace_block(text: str, block: str) -> str:
    """text with the part from START to END (markers included) replaced by block; ValueError without a block.

    Args:
        text: a markdown file's text holding START and END once each, in that order; block: the new block.
    Returns:
        the new text.
    """
    i, j = text.find(START), text.find(END)
    if i < 0 or j < i:
        raise ValueError(f"no {START} ... {END} block")
    return text[:i] + block + text[j + len(END) :]


def with_headline(markdown: str, summary: dict) -> str:
    """The report's markdown with the headline block before its first `## ` section (at its end if none)."""
    block = render_headline(summary)
    i = markdown.find("\n## ")
    return markdown + "\n\n" + block + "\n" if i < 0 else markdown[: i + 1] + block + "\n" + markdown[i:]


def main(argv=None) -> int:
    """`python -m trajdiff.report.headline --readme README.md`: refresh (or with --check, verify) the headline block.

    Args:
        argv: the command line (sys.argv[1:] when None).
    Returns:
        0 on success; 1 when --check finds the block stale; 2 when the file has no block.
    """
    ap = argparse.ArgumentParser(prog="python -m trajdiff.report.headline", description=__doc__)
    ap.add_argument("--readme", default="README.md", help="the markdown file holding the headline block")
    ap.add_argument("--summary", default="reports/summary.json", help="the report stage's summary")
    ap.add_argument("--check", action="store_true", help="only check that the block is up to date")
    ap.add_argument("--tables-root", default=".", help="where tables/test/<problem>/time_to_solution.json are")
    args = ap.parse_args(argv)
    setup_logging()

    def edit(text: str) -> str:
        summary = json.loads(Path(args.summary).read_text(encoding="utf-8"))
        return replace_block(
            text, render_headline(summary, load_table3(list(summary["claims"]), Path(args.tables_root)))
        )

    stale = f"the headline block differs from {args.summary}; run `make readme`"
    return rewrite_generated(args.readme, edit, check=args.check, stale=stale)


if __name__ == "__main__":
    sys.exit(main())
