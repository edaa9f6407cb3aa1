"""DVC stage `report`: reports/summary.json and reports/report.md (Tables 1-2 beside the paper's, claims, figures)."""

import logging
from pathlib import Path

from trajdiff.arms import ARMS, PRIMARY, REFINED_PRIMARY, guided, ordered, present, sample_files
from trajdiff.dataset.generate import params_from_table
from trajdiff.evaluation.figures import gt_curves_figure, samples_figure, solve_time_cdf_figure, violation_cdf_figure
from trajdiff.evaluation.paper_tables import candidate_batches, load_samples, table2, time_bootstraps
from trajdiff.infra.io import read_json, read_parquet, write_bytes_atomic, write_json
from trajdiff.infra.machine import machine_tags
from trajdiff.infra.runtime import load_params, run_stage, setup_logging
from trajdiff.infra.tracking import pipeline_timing, stage_run
from trajdiff.problems import problem_from
from trajdiff.report.beyond_paper import markdown_sampling, sampling_claims
from trajdiff.report.claims import claims, markdown_trained
from trajdiff.report.document import render_markdown
from trajdiff.report.headline import with_headline
from trajdiff.report.table3 import load_table3
from trajdiff.report.term_diagnostics import diagnostics_section
from trajdiff.report.timing import timing_section

logger = logging.getLogger(__name__)

VERDICT_CODE = {"supported": 1, "inconclusive": 0, "not supported": -1}


def problem_report(params, name: str, figdir: Path) -> dict:
    """One problem's summary entry, bootstraps, claims, candidates, val numbers and figures (caption -> path)."""
    tables, samples_dir = Path("tables") / "test" / name, Path("samples") / "test" / name
    t1 = read_json(tables / "table1.json")  # a missing or damaged input: one line naming it and its stage
    val = read_json(Path("tables") / "val" / name / "table1.json")
    warm_path = tables / "warmstart.parquet"
    warm = None
    if warm_path.exists():
        warm = read_parquet(warm_path, required=("method",)).assign(method=lambda d: d.method.astype(str))
    if warm is None:
        logger.warning("%s not found, Table 2 left empty", warm_path)
    ev = params.evaluate
    t2 = table2(warm) if warm is not None else {}
    tboot = time_bootstraps(warm, n_boot=ev.bootstrap, seed=ev.seed) if warm is not None else {}
    tgiven = time_bootstraps(warm, n_boot=ev.bootstrap, seed=ev.seed, resample_seeds=False) if warm is not None else {}
    pooled = {m: d["pooled"] for m, d in t1["table1"].items()}
    entry = {
        m: {
            "table1": pooled.get(m),
            "table2": t2.get(m),
            "per_seed": t1["table1"].get(m, {}).get("per_seed"),
            "terms": t1["table1"].get(m, {}).get("terms"),
        }
        for m in ordered(set(pooled) | set(t2))
    }
    verdicts = claims(
        pooled, t1["bootstrap"], t2, tboot, given=t1["bootstrap_given_models"], pairs=t1["seed_pairs"], tgiven=tgiven
    )

    problem, variants = problem_from(params, name), ordered(params.variants)
    label = problem.label
    seed = 0 if 0 in params.seeds else params.seeds[0]
    probs = read_parquet(Path("data") / name / "problems.parquet")
    p_by_id = dict(zip(probs.problem_id, params_from_table(problem, probs)))
    figs = {}
    shown = load_samples(samples_dir, [seed], methods=variants, with_x=True)
    figs[f"{label}: trajectory samples (seed {seed}, 3 test set-ups)"] = samples_figure(
        problem, shown, p_by_id, figdir / f"{name}_samples.png", seed=seed
    )
    for arm, what in ((REFINED_PRIMARY[0], "projected"), (guided(PRIMARY[0]).name, "guided")):
        both = [a for a in (ARMS[arm].base, arm) if a in present(params.variants)]
        if len(both) == 2:
            figs[f"{label}: raw vs {what} samples of the constrained model (seed {seed})"] = samples_figure(
                problem,
                load_samples(samples_dir, [seed], methods=both, with_x=True),
                p_by_id,
                figdir / f"{name}_{what}_samples.png",
                seed=seed,
                rows=both,
            )
    figs[f"{label}: CDF of the violation of raw samples"] = violation_cdf_figure(
        load_samples(samples_dir, params.seeds, methods=present(params.variants)),
        figdir / f"{name}_violation_cdf.png",
        title=label,
    )
    if warm is not None:
        figs[f"{label}: CDF of the warm-start time (converged runs)"] = solve_time_cdf_figure(
            warm, figdir / f"{name}_solve_time_cdf.png", title=label
        )
    sampling = sampling_summary(params, name, t1)
    return {
        "entry": entry,
        "sampling": sampling,
        "verdicts": verdicts,
        "figures": figs,
        "val": val,
        "bootstrap": {**t1["bootstrap"], "time_median": tboot},
        "bootstrap_given_models": {**t1["bootstrap_given_models"], "time_median": tgiven},
        "seed_pairs": t1["seed_pairs"],
        "trained": t1.get("trained", {}),
        "candidates": candidate_batches(warm, ev.candidates_k) if warm is not None else {},
    }


def sampling_summary(params, name: str, t1: dict) -> dict:
    """The sampling-time arms of one problem: Table 1 rows, objective of feasible samples, cost, claims (e)-(g)."""
    timing = Path("metrics/sample") / "test" / name
    cost = {}
    for arm in [a for a in present(params.variants) if ARMS[a].sampling_time]:
        stems = sample_files([arm], params.seeds)
        recs = [read_json(timing / f"{s}.json") for s in stems if (timing / f"{s}.json").exists()]
        keys = ("extra_time_per_sample_s", "extra_cost_ratio", "tf_rel_change_mean", "control_rms_change")
        cost[arm] = {
            k: (sum(r[k] for r in recs) / len(recs) if recs and all(r.get(k) is not None for r in recs) else None)
            for k in keys
        }
    pooled = {m: d["pooled"] for m, d in t1["table1"].items()}
    return {
        "table1": pooled,
        "objective": t1.get("objective", {}),
        "cost": cost,
        "refined": t1.get("refined", {}),
        "claims": sampling_claims(pooled, t1.get("refined", {}), cost),
    }


def headline(summary: dict, problems) -> dict:
    """The numbers logged as MLflow metrics."""
    out = {}
    for p in problems:
        for m, d in summary[p].items():
            t1, t2 = d["table1"] or {}, d["table2"] or {}
            out[f"{p}.{m}"] = {
                "v_mean": t1.get("mean"),
                "v_q25": t1.get("q25"),
                "feasible_permille": t1.get("feasible_permille"),
                "time_median": t2.get("time_median"),
                "converged_rate": t2.get("converged_rate"),
            }
        for key in ("bootstrap", "bootstrap_given_models"):
            b = summary[key][p]
            out[f"{p}.{key}"] = {
                k: {s: b[k][s] for s in ("estimate", "lo", "hi")} for k in ("q25", "feasible_permille")
            }
        out[f"{p}.seed_pair_wins"] = {k: v["wins"] for k, v in summary["seed_pairs"][p].items()}
        out[f"{p}.val"] = {
            m: {k: d["pooled"][k] for k in ("mean", "q25", "feasible_permille")}
            for m, d in summary["val"][p]["table1"].items()
        }
        out[f"{p}.claim"] = {k: VERDICT_CODE[c["verdict"]] for k, c in summary["claims"][p].items()}
    return out


def guidance_text(params, problems) -> str:
    """The violation guidance's params per problem, as the report states them."""
    g = params.sampling.violation_guidance
    return "; ".join(
        f"{p}: last {g[p].last_steps} steps, scale {g[p].scale}, max move {g[p].max_move}" for p in problems if p in g
    )


def table2_headline(summary: dict, problems) -> dict:
    """Table 2's headline for `dvc exp show` (metrics/headline/table2.json): the median total time (sampling per
    sample + solve, over converged solves) of the two primary arms per problem; the rest is in the report."""
    return {
        p: {m: ((summary[p].get(m) or {}).get("table2") or {}).get("time_median") for m in PRIMARY} for p in problems
    }


def projection_text(params, problems) -> str:
    """The projection's settings per problem, e.g. 'tabletop 300 steps at most, lr 0.03, fp32; twocar 100 ...'."""
    cfgs = {name: params.projection.for_problem(name) for name in problems}

    def text(c) -> str:
        stall = f", stopping a sample whose V stays above {c.stall_ratio:g}x its V {c.stall_window} steps before"
        stall = stall if c.stall_window else ""
        return f"{c.steps} steps at most, lr {c.lr}, {c.precision}{stall}"

    return "; ".join(f"{name} {text(c)}" for name, c in cfgs.items())


def main() -> None:
    setup_logging()
    params = load_params()
    problems = list(params.problems)
    out, figdir = Path("reports"), Path("reports") / "figures"
    keys = ("bootstrap", "bootstrap_given_models", "seed_pairs", "trained", "candidates", "val", "sampling")
    summary = {"profile": params.profile, "machine": machine_tags(), "claims": {}, **{k: {} for k in keys}}
    figures = {}
    stage_params = {"evaluate": params.evaluate.model_dump(), "problems": problems, "seeds": list(params.seeds)}
    inputs = [  # the stage's data deps, per problem
        path
        for p in problems
        for path in (f"data/{p}", f"gt/{p}/curve.parquet", f"tables/val/{p}", f"tables/test/{p}")
        + (f"samples/test/{p}", f"metrics/sample/test/{p}")
    ]
    with stage_run("report", profile=params.profile, params=stage_params, inputs=inputs) as run:
        for name in problems:
            r = problem_report(params, name, figdir)
            summary[name], summary["claims"][name] = r["entry"], r["verdicts"]
            for k in keys:
                summary[k][name] = r[k]
            figures.update(r["figures"])
        summary["table3"] = load_table3(problems)  # the README's Table 3 (the time_to_solution stages' headlines)
        summary["timing"] = pipeline_timing()  # this pipeline's stages before the report, beside summary["machine"]
        curves = {
            n: read_parquet(Path("gt") / n / "curve.parquet")
            for n in problems
            if (Path("gt") / n / "curve.parquet").exists()
        }
        if curves:
            figures["Ground-truth violation of forward-noised training data (paper Fig. 4)"] = gt_curves_figure(
                curves, figdir / "gt_curves.png"
            )
        diagnostics, diag_figures = diagnostics_section(problems, params.variants, params.seeds, figdir)
        figures.update(diag_figures)
        write_json(summary, out / "summary.json")
        write_json(table2_headline(summary, problems), Path("metrics/headline/table2.json"))
        rel = {cap: Path(path).relative_to(out).as_posix() for cap, path in figures.items()}
        extra = "\n".join(
            [
                "## Beyond the paper: constraint handling at sampling time",
                "",
                f"Each raw sample moved by terminal projection (Adam on V in the normalised box, "
                f"{projection_text(params, problems)}; `trajdiff.online.projection`), before "
                "any NLP solve: the arms *+ proj.* (a 2 × 2 design of training-time term × projection, plus "
                "projection of uniform guesses, the optimiser alone). The arms *+ guid.* instead move the mean of "
                "the last reverse steps against ∇V of the predicted clean sample (`diffusion.guidance`; "
                f"{guidance_text(params, problems)}), sampled in the same pass as the unguided samples; the arms "
                "*+ guid. + proj.* project the guided samples (both methods; their moves are measured from the guided "
                "samples). The t_f gap is t_f / best known − 1 over the feasible samples; the extra cost is the "
                "methods' wall time per sample, beside the unguided sampling's. Their warm starts are in Table 2. "
                "Verdicts use the two-level paired bootstrap.",
                "",
                markdown_sampling(summary, problems),
                "",
                *markdown_trained(summary["trained"], problems),
                *diagnostics,
                *timing_section(summary["timing"], summary["machine"]),
            ]
        )
        md = render_markdown(
            summary, summary["claims"], problems=problems, figures=rel, solver=params.solver.method, extra=extra
        )
        md = with_headline(md, summary)  # the README's headline tables, from the same summary
        write_bytes_atomic(md.encode(), out / "report.md")
        run.log_metrics(headline(summary, problems))
        run.set_tags({f"claim.{p}.{k}": c["verdict"] for p in problems for k, c in summary["claims"][p].items()})
        run.set_tags(
            {f"claim.{p}.{k}": c["verdict"] for p in problems for k, c in summary["sampling"][p]["claims"].items()}
        )
        for f in [out / "report.md", out / "summary.json", *figures.values()]:
            run.log_artifact(f, "report" if Path(f).parent == out else "report/figures")


if __name__ == "__main__":
    run_stage(main)
