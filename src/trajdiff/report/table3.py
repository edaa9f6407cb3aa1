"""The report's Table 3 (time to solution, spec 6b): the time_to_solution stage's medians, ratio and curves."""

from __future__ import annotations

from pathlib import Path

from trajdiff.arms import ordered
from trajdiff.evaluation.time_to_solution import BUDGETS_S
from trajdiff.infra.io import read_json


def ms(v: float | None) -> str:
    """A Table 3 time in ms; None (no such solve: inf) is "never"."""
    return "never" if v is None else f"{1000 * v:.1f}"


def pct(v: float | None) -> str:
    """A Table 3 relative gap in %; None (no solution yet: inf) is "∞"."""
    return "∞" if v is None else f"{100 * v:.2f} %"


def markdown_table3(tables: dict, problems) -> str:
    """Table 3 as markdown: per problem and arm the medians of summarise(), then the best learned / best baseline
    ratio with its interval, then the machine. tables: problem -> summarise()'s headline (with k, workers, machine).
    A time or gap of None is "never" (no such solve; inf)."""
    lines = [
        "| test | arm | first feasible ms | within 1 % ms | gap at 20 ms | gap at 50 ms |",
        "|---|---|---|---|---|---|",
    ]
    notes = []
    for p in [q for q in problems if q in tables]:
        h = tables[p]
        for arm in ordered([a for a, v in h.items() if isinstance(v, dict) and "t_within_1pct_s" in v]):
            v = h[arm]
            lines.append(
                f"| {p} | {arm} | {ms(v['t_first_feasible_s'])} | {ms(v['t_within_1pct_s'])} | "
                f"{pct(v['gap_at_20ms'])} | {pct(v['gap_at_50ms'])} |"
            )
        r = h.get("ratio_within_1pct", {})
        if r.get("estimate") is not None:
            ci = "" if r.get("lo") is None or r.get("hi") is None else f" [{r['lo']:.2f}, {r['hi']:.2f}]"
            lines.append(
                f"| {p} | {h['best_learned']} / {h['best_baseline']}, within 1 % ms, 95 % CI | | "
                f"{r['estimate']:.2f}×{ci} | | |"
            )
        m = h.get("machine", {})
        notes.append(
            f"{p}: {h.get('n_problems')} instances, k = {h.get('k')}, {h.get('workers')} solver processes; "
            f"{m.get('machine.cpu', '?')} ({m.get('machine.isa', '?')}, {m.get('machine.cores', '?')} cores)"
        )
    return "\n".join(lines + [""] + [f"- {n}" for n in notes])


def load_table3(problems, root: Path = Path(".")) -> dict:
    """{problem: the time_to_solution stage's headline} (root/tables/test/<problem>/time_to_solution.json), for the
    problems whose stage has run."""
    paths = {p: root / "tables" / "test" / p / "time_to_solution.json" for p in problems}
    return {p: read_json(path)[p] for p, path in paths.items() if path.exists()}


def table3_section(problems, root: Path = Path(".")) -> list[str]:
    """Table 3 (time to solution) and its anytime curves, for the problems whose time_to_solution stage has run:
    root/tables/test/<problem>/time_to_solution.json, and the figure root/plots/time_to_solution/<problem>.png
    (linked from reports/); [] when no problem has one."""
    tables = load_table3(problems, root)
    if not tables:
        return []
    figs = [p for p in tables if (root / "plots" / "time_to_solution" / f"{p}.png").exists()]
    budgets = " and ".join(f"{round(b * 1000)} ms" for b in BUDGETS_S)
    return [
        "## Table 3: time to solution (beyond the paper)",
        "",
        "One test instance at a time, the model already loaded: the clock starts when the instance arrives; each "
        "arm draws k candidates for it alone, refines them (projection for *_proj*) and solves them on solver "
        "processes built beforehand, in parallel. Medians over instances, pooled over model seeds; the gap is to "
        f"the best known objective (the data's and every arm's solves), of the best solution so far at {budgets}; "
        "the ratio's interval is the two-level paired bootstrap (seeds, then instances).",
        "",
        markdown_table3(tables, problems),
        "",
        *[f"![Table 3 anytime curves, {p}](../plots/time_to_solution/{p}.png)\n" for p in figs],
    ]
