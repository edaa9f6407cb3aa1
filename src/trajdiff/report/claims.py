"""The paper's claims (a)-(d) judged with two-level intervals, and the number formatting of the report's text."""

from __future__ import annotations

import numpy as np

from trajdiff import arms
from trajdiff.arms import BASELINE, PRIMARY
from trajdiff.evaluation.bootstrap import ci_excludes_zero
from trajdiff.evaluation.figures import problem_label

CLAIMS = {
    "a": "constrained has a lower 25 %-quantile of V than vanilla",
    "b": "constrained has a higher feasible ratio than vanilla",
    "c": "both diffusion models warm-start faster (median time) than uniform",
    "d": "constrained and vanilla warm-start times are similar (medians within 25 %)",
}
SIMILAR_TOL = 0.25  # claim (d): medians within 25 % of the smaller one
MIN_CONVERGED = 10  # fewer converged warm starts per method than this: claims (c), (d) inconclusive


def num(x, digits: int = 2) -> str:
    """A table cell: '—' for missing, scientific for tiny non-zero values."""
    if x is None or not np.isfinite(x):
        return "—"
    return f"{x:.1e}" if 0 < abs(x) < 0.5 * 10**-digits else f"{x:.{digits}f}"


def ci_text(b: dict, unit: str = "") -> str:
    """One interval in words: the difference, its 95 % CI and what was resampled."""
    if b.get("resampled", "seeds+problems") == "problems":
        over = f"given these trained models ({b['n_problems']} problems resampled)"
    else:
        over = (
            f"resampling {b.get('n_seeds_a', '?')} × {b.get('n_seeds_b', '?')} model seeds and "
            f"{b['n_problems']} problems"
        )
    return (
        f"Δ = {num(b['estimate'], 3)}{unit}, 95 % CI [{num(b['lo'], 3)}, {num(b['hi'], 3)}]{unit} {over}, "
        f"{b['n_boot']} replicates, P({b['a']} better) = {num(b['p_a_better'])}"
    )


def extra_text(given: dict | None, pairs: dict | None, unit: str = "") -> str:
    """The problem-only interval and the seed-pair wins, appended to a claim's text."""
    out = ""
    if given and given.get("estimate") is not None:
        out += f"; {ci_text(given, unit)}"
    if pairs and pairs.get("pairs"):
        out += f"; seed pairs favouring {pairs['a']}: {pairs['wins']}/{pairs['pairs']}"
    return out


def directional(b: dict | None, better_negative: bool) -> str:
    """supported / not supported (CI on the wrong side) / inconclusive (CI covers 0)."""
    if not b or b.get("estimate") is None:
        return "inconclusive"
    if not ci_excludes_zero(b):
        return "inconclusive"
    return "supported" if (b["hi"] < 0) == better_negative else "not supported"


def claims(
    t1: dict,
    boot: dict,
    t2: dict,
    tboot: dict,
    *,
    given: dict | None = None,
    pairs: dict | None = None,
    tgiven: dict | None = None,
) -> dict:
    """The paper's claims (a)-(d) for one problem, each with a verdict and the numbers behind it.

    The verdicts use the two-level (seeds + problems) intervals; the problem-only ones and the seed-pair
    win counts are quoted beside them.

    Args:
        t1: {method: pooled stats}; boot: {"q25": ..., "feasible_permille": ...} two-level paired bootstraps;
        t2: {method: table2 stats} ({} without warm starts); tboot: time_bootstraps(...) results (two-level);
        given, tgiven: the same bootstraps given the trained models; pairs: {stat: seed_pair_wins(...)}.
    Returns:
        {"a".."d": {"claim", "verdict" ('supported' | 'not supported' | 'inconclusive'), "text"}}.
    """
    given, pairs, tgiven = given or {}, pairs or {}, tgiven or {}
    (A, B), U = PRIMARY, BASELINE
    c, v = t1.get(A, {}), t1.get(B, {})
    b = boot.get("q25")
    out = {
        "a": (
            directional(b, True),
            f"q25 of V: constrained {num(c.get('q25'), 3)} vs vanilla {num(v.get('q25'), 3)}; "
            + (ci_text(b) if b else "no bootstrap")
            + extra_text(given.get("q25"), pairs.get("q25")),
        ),
        "b": _claim_b(c, v, boot.get("feasible_permille"), given, pairs),
    }
    med = {m: (t2.get(m) or {}).get("time_median") for m in (A, B, U)}
    few = [m for m in med if (t2.get(m) or {}).get("n_converged", 0) < MIN_CONVERGED]
    few_text = f" — too few converged warm starts (< {MIN_CONVERGED}) for {', '.join(few)}" if few else ""
    medians = "median total time: " + ", ".join(f"{m} {num(med[m], 4)} s" for m in med)
    if not t2:
        out["c"] = out["d"] = ("inconclusive", "no warm-start results")
        return _claim_dicts(out)
    out["c"] = ("inconclusive", medians + few_text) if few else _claim_c(medians, tboot, tgiven)
    out["d"] = ("inconclusive", medians + few_text) if set(few) & {A, B} else _claim_d(med, tboot, tgiven)
    return _claim_dicts(out)


def _claim_dicts(out: dict) -> dict:
    return {k: {"claim": CLAIMS[k], "verdict": vd, "text": t} for k, (vd, t) in out.items()}


def _claim_b(c: dict, v: dict, b: dict | None, given: dict, pairs: dict) -> tuple[str, str]:
    """Claim (b), the feasible ratio: (verdict, text)."""
    text = (
        f"feasible ratio: constrained {num(c.get('feasible_permille'), 1)}‰ "
        f"vs vanilla {num(v.get('feasible_permille'), 1)}‰; "
    )
    text += (ci_text(b, "‰") if b else "no bootstrap") + extra_text(
        given.get("feasible_permille"), pairs.get("feasible_permille"), "‰"
    )
    if b and b.get("lo") == b.get("hi") == 0:
        text += " (no feasible samples to compare)"
    return directional(b, False), text


def _claim_c(medians: str, tboot: dict, tgiven: dict) -> tuple[str, str]:
    """Claim (c), both diffusion models faster than uniform, with enough converged warm starts: (verdict, text)."""
    (A, B), U = PRIMARY, BASELINE
    bc, bv = tboot.get(f"{A}_vs_{U}"), tboot.get(f"{B}_vs_{U}")
    verdicts = {directional(bc, True), directional(bv, True)}
    verdict = (
        "supported" if verdicts == {"supported"} else "not supported" if "not supported" in verdicts else "inconclusive"
    )
    return (
        verdict,
        f"{medians}; constrained − uniform: {ci_text(bc, ' s')}; vanilla − uniform: {ci_text(bv, ' s')}"
        + extra_text(tgiven.get(f"{A}_vs_{U}"), None, " s"),
    )


def _claim_d(med: dict, tboot: dict, tgiven: dict) -> tuple[str, str]:
    """Claim (d), similar warm-start times, with enough converged warm starts: (verdict, text)."""
    A, B = PRIMARY
    lo_med = min(med[A], med[B])
    rel = abs(med[A] - med[B]) / lo_med
    b = tboot.get(f"{A}_vs_{B}")
    ci_rel = max(abs(b["lo"]), abs(b["hi"])) / lo_med if b and b.get("lo") is not None else float("inf")
    verdict = "not supported" if rel > SIMILAR_TOL else "supported" if ci_rel <= SIMILAR_TOL else "inconclusive"
    text = (
        f"medians constrained {num(med[A], 4)} s vs vanilla {num(med[B], 4)} s differ by "
        f"{num(100 * rel, 1)} % of the smaller (limit {SIMILAR_TOL:.0%}); the 95 % CI of the difference reaches "
        f"{num(100 * ci_rel, 1)} %"
        + ("" if b is None else f"; {ci_text(b, ' s')}")
        + extra_text(tgiven.get(f"{A}_vs_{B}"), None, " s")
    )
    return verdict, text


def markdown_claims(all_claims: dict) -> str:
    """The Claims section: an overview table, then each verdict with its numbers."""
    problems = list(all_claims)
    lines = ["| Claim | " + " | ".join(problem_label(p) for p in problems) + " |", "|---|" + "---|" * len(problems)]
    for k, claim in CLAIMS.items():
        lines.append(f"| ({k}) {claim} | " + " | ".join(all_claims[p][k]["verdict"] for p in problems) + " |")
    for p in problems:
        lines += ["", f"**{problem_label(p)}**", ""]
        lines += [f"- ({k}) *{c['claim']}* — **{c['verdict']}**. {c['text']}." for k, c in all_claims[p].items()]
    return "\n".join(lines)


def markdown_trained(trained: dict, problems) -> list[str]:
    """The section on the trained arms beyond the paper's pair, each against the trained arms it is compared with
    (table1.json's "trained"): the two-level intervals of q25 and the feasible ratio, and the seed pairs; [] if none.
    """

    def cell(b: dict, digits: int) -> str:
        return f"{num(b.get('estimate'), digits)} [{num(b.get('lo'), digits)}, {num(b.get('hi'), digits)}]"

    rows = [
        f"| {problem_label(p)} | {arms.label(c['q25']['a'])} − {arms.label(c['q25']['b'])} | {cell(c['q25'], 3)} | "
        f"{cell(c['feasible_permille'], 1)} | {c['seed_pairs_q25']['wins']} / {c['seed_pairs_q25']['pairs']} |"
        for p in problems
        for c in (trained.get(p) or {}).values()
    ]
    if not rows:
        return []
    return [
        "## Beyond the paper: the other trained arms",
        "",
        "Test, raw samples: the differences a − b of the 25 %-quantile of V (lower is better) and of the feasible "
        "ratio (higher is better), each with its two-level paired 95 % interval (model seeds, then problems), and "
        "the seed pairs (seed of a, seed of b) whose q25 favours a.",
        "",
        "| problem | a − b | Δ q25 of V [95 % CI] | Δ feasible ‰ [95 % CI] | seed pairs favouring a (q25) |",
        "|---|---|---|---|---|",
        *rows,
        "",
    ]
