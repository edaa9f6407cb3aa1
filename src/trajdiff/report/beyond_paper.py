"""The report's section beyond the paper: the sampling-time arms (projection, guidance), claims (e)-(g), and every
arm against the arms it is compared with (the baselines: uniform guesses, nearest-neighbour retrieval)."""

from __future__ import annotations

from trajdiff import arms
from trajdiff.arms import REFINED_BASELINE, REFINED_PRIMARY
from trajdiff.evaluation.figures import problem_label
from trajdiff.report.claims import ci_text, directional, num

TARGET_FEASIBLE_PERMILLE = 950.0  # issue #11: constrained_proj raw feasible ratio on test
MAX_COST_RATIO = 0.5  # issue #11: the projection at most half the unguided sampling time per sample
SAMPLING_CLAIMS = {
    "e": f"constrained_proj: >= {TARGET_FEASIBLE_PERMILLE:.0f} permille feasible samples before any solve, "
    f"the projection costing <= {MAX_COST_RATIO}x the sampling per sample",
    "f": "constrained_proj beats uniform_proj (the optimiser alone): a higher feasible ratio and a lower median "
    "objective of its feasible samples",
    "g": "the training-time term still matters once projection is on: constrained_proj beats vanilla_proj "
    "on the feasible ratio",
}


def _cis(items) -> str:
    """'what: interval; ...' for (what, bootstrap, unit) triples ('no data' where a bootstrap is empty)."""
    return "; ".join(
        f"{what}: {ci_text(b, unit) if b and b.get('estimate') is not None else 'no data'}" for what, b, unit in items
    )


def sampling_claims(t1: dict, refined: dict, cost: dict) -> dict:
    """Verdicts (e)-(g) for one problem from the two-level bootstraps of evaluate.refined_comparisons.

    Args:
        t1: {arm: pooled Table 1 stats}; refined: {"<a>_vs_<b>": {stat: bootstrap}}; cost: {arm: {
        "extra_cost_ratio": mean over seeds of the method's extra time / sampling time per sample, ...}}.
    Returns:
        {"e".."g": {"claim", "verdict", "text"}}.
    """
    (a, b), u = REFINED_PRIMARY, REFINED_BASELINE
    out = {}
    feas, ratio = (t1.get(a) or {}).get("feasible_permille"), (cost.get(a) or {}).get("extra_cost_ratio")
    if feas is None or ratio is None:
        out["e"] = ("inconclusive", "no constrained_proj samples or no timing")
    else:
        ok = feas >= TARGET_FEASIBLE_PERMILLE and ratio <= MAX_COST_RATIO
        out["e"] = (
            "supported" if ok else "not supported",
            f"feasible {num(feas, 1)}‰ (target ≥ {TARGET_FEASIBLE_PERMILLE:.0f}‰); projection "
            f"{num(ratio, 3)}× the sampling time per sample (limit {MAX_COST_RATIO}×)",
        )
    fu = refined.get(f"{a}_vs_{u}", {})
    vf, vo = directional(fu.get("feasible_permille"), False), directional(fu.get("rel_objective_median"), True)
    verdict = (
        "supported" if vf == vo == "supported" else "not supported" if "not supported" in (vf, vo) else "inconclusive"
    )
    text = _cis(
        [
            ("feasible ratio", fu.get("feasible_permille"), "‰"),
            ("median t_f / best known − 1 of feasible samples", fu.get("rel_objective_median"), ""),
        ]
    )
    out["f"] = (verdict, text)
    fv = refined.get(f"{a}_vs_{b}", {})
    out["g"] = (
        directional(fv.get("feasible_permille"), False),
        _cis(
            [
                ("feasible ratio", fv.get("feasible_permille"), "‰"),
                ("q25 of V", fv.get("q25"), ""),
                ("median objective gap", fv.get("rel_objective_median"), ""),
            ]
        ),
    )
    return {k: {"claim": SAMPLING_CLAIMS[k], "verdict": vd, "text": t} for k, (vd, t) in out.items()}


def markdown_sampling(summary: dict, problems) -> str:
    """The sampling-time arms per problem: V, feasibility, objective of feasible samples, cost and how far they moved,
    then the verdicts (e)-(g)."""
    rows = [
        "| Problem | Arm | Mean V | 25%-Quantile | Feasible | Median t_f gap (feasible) | Extra cost / sample "
        "| ×sampling | mean abs. Δt_f / t_f | RMS Δu (box) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines = []
    for p in problems:
        s = summary.get("sampling", {}).get(p) or {}
        for m in arms.ordered(s.get("table1", {})):
            t, o, c = s["table1"][m], (s.get("objective") or {}).get(m) or {}, (s.get("cost") or {}).get(m) or {}
            ms = c.get("extra_time_per_sample_s")
            rows.append(
                f"| {problem_label(p)} | {arms.label(m)} | {num(t.get('mean'), 3)} | {num(t.get('q25'), 3)} | "
                f"{num(t.get('feasible_permille'), 1)}‰ | {num(o.get('rel_objective_median'), 4)} | "
                f"{'—' if ms is None else f'{1000 * ms:.1f} ms'} | {num(c.get('extra_cost_ratio'), 3)} | "
                f"{num(c.get('tf_rel_change_mean'), 3)} | {num(c.get('control_rms_change'), 3)} |"
            )
        if s.get("claims"):
            lines += ["", f"**{problem_label(p)}**", ""]
            lines += [f"- ({k}) *{c['claim']}* — **{c['verdict']}**. {c['text']}." for k, c in s["claims"].items()]
    return "\n".join(rows + lines + ["", markdown_comparisons(summary, problems)])


def _delta(b: dict | None, digits: int, scale: float = 1.0) -> str:
    """'Δ [lo, hi]' of a bootstrap, each times scale ('—' when it has no estimate)."""
    if not b or b.get("estimate") is None:
        return "—"
    est, lo, hi = (None if b.get(k) is None else scale * b[k] for k in ("estimate", "lo", "hi"))
    return f"{num(est, digits)} [{num(lo, digits)}, {num(hi, digits)}]"


def markdown_comparisons(summary: dict, problems) -> str:
    """Each arm against the arms it is compared with (Arm.compare_with): the two-level paired intervals of the
    sampling-time arms' samples (evaluate.refined_comparisons) and of the warm-start median time (Table 2).

    Args:
        summary: the report's summary ("sampling": {problem: {"refined"}}, "bootstrap": {problem: {"time_median"}}).
    Returns:
        a markdown heading and table, one row per problem and compared pair.
    """
    rows = [
        "### Each arm against the arms it is compared with",
        "",
        "Two-level paired bootstrap, 95 % CI; feasible ratio and t_f gap of the samples before any solve "
        "(sampling-time arms), median warm-start time of converged solves (arms in Table 2).",
        "",
        "| Problem | a − b | Δ feasible ‰ | Δ median t_f gap of feasible samples | Δ median warm-start time [s] |",
        "|---|---|---|---|---|",
    ]
    for p in problems:
        refined = (summary.get("sampling", {}).get(p) or {}).get("refined") or {}
        times = (summary.get("bootstrap", {}).get(p) or {}).get("time_median") or {}
        for key in list(refined) + [k for k in times if k not in refined]:
            a, _, b = key.partition("_vs_")
            r = refined.get(key, {})
            rows.append(
                f"| {problem_label(p)} | {arms.label(a)} − {arms.label(b)} | "
                f"{_delta(r.get('feasible_permille'), 1)} | {_delta(r.get('rel_objective_median'), 4)} | "
                f"{_delta(times.get(key), 4)} |"
            )
    return "\n".join(rows)
