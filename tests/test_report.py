"""The report: markdown tables, claim verdicts, and the evaluate + report stages end to end on synthetic inputs."""

import itertools
import json
import math
import runpy
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import yaml

from trajdiff.dataset.generate import instances_table, params_from_table, split_instances
from trajdiff.infra.config import render_profile
from trajdiff.infra.io import write_json, write_parquet
from trajdiff.modeling.sampler import samples_table
from trajdiff.problems import get_problem
from trajdiff.report.claims import claims, markdown_trained
from trajdiff.report.document import markdown_seeds_terms, markdown_table1, markdown_table2, paper_table

STAGES = Path(__file__).resolve().parents[1] / "stages"
T1_KEYS = {"n", "mean", "std", "q25", "median", "feasible_permille"}
T2_KEYS = {
    "n",
    "n_converged",
    "converged_rate",
    "time_mean",
    "time_std",
    "time_q25",
    "time_median",
    "solve_median",
    "sample_median",
    "solve_mean",
    "iterations_mean",
    "iterations_median",
    "rel_objective_mean",
    "rel_objective_median",
    "best_known_rate",
}


def _boot(est, lo, hi, stat="q25"):
    return {
        "estimate": est,
        "lo": lo,
        "hi": hi,
        "p_a_better": 0.9,
        "n_problems": 20,
        "n_boot": 100,
        "stat": stat,
        "a": "constrained",
        "b": "vanilla",
    }


def _t2(med, n_conv=20):
    return {"time_median": med, "n_converged": n_conv, "n": 30, "converged_rate": n_conv / 30}


def test_claim_verdicts():
    t1 = {"constrained": {"q25": 0.04, "feasible_permille": 58.3}, "vanilla": {"q25": 0.11, "feasible_permille": 8.5}}
    boot = {"q25": _boot(-0.07, -0.1, -0.03), "feasible_permille": _boot(49.8, -2.0, 90.0, "feasible_permille")}
    t2 = {"constrained": _t2(1.36), "vanilla": _t2(1.37), "uniform": _t2(22.7)}
    tb = {
        "constrained_vs_uniform": _boot(-21, -25, -18),
        "vanilla_vs_uniform": _boot(-21, -25, -17),
        "constrained_vs_vanilla": _boot(-0.01, -0.2, 0.2),
    }
    c = claims(t1, boot, t2, tb)
    assert [c[k]["verdict"] for k in "abcd"] == ["supported", "inconclusive", "supported", "supported"]
    assert "-0.100" in c["a"]["text"] and "20 problems" in c["a"]["text"]
    # wrong-side CI, a wide time CI, and too few converged runs
    c = claims(
        t1,
        {"q25": _boot(0.07, 0.03, 0.1), "feasible_permille": _boot(5, 1, 9)},
        t2,
        {**tb, "constrained_vs_vanilla": _boot(0.1, -0.9, 1.0)},
    )
    assert [c[k]["verdict"] for k in "abcd"] == ["not supported", "supported", "supported", "inconclusive"]
    c = claims(t1, boot, {**t2, "vanilla": _t2(3.0)}, tb)
    assert c["d"]["verdict"] == "not supported"
    c = claims(t1, boot, {**t2, "uniform": _t2(22.7, n_conv=3)}, tb)
    assert c["c"]["verdict"] == "inconclusive" and "too few" in c["c"]["text"] and c["d"]["verdict"] == "supported"
    assert claims(t1, boot, {}, {})["c"]["verdict"] == "inconclusive"


def test_verdicts_follow_the_two_level_interval_not_the_problem_only_one():
    t1 = {"constrained": {"q25": 0.04, "feasible_permille": 58.3}, "vanilla": {"q25": 0.11, "feasible_permille": 8.5}}
    two = {
        "q25": {**_boot(-0.07, -0.2, 0.05), "resampled": "seeds+problems", "n_seeds_a": 3, "n_seeds_b": 3},
        "feasible_permille": {**_boot(49.8, 10.0, 90.0, "feasible_permille"), "resampled": "seeds+problems"},
    }
    given = {
        "q25": {**_boot(-0.07, -0.1, -0.03), "resampled": "problems"},
        "feasible_permille": {**_boot(49.8, 30.0, 70.0, "feasible_permille"), "resampled": "problems"},
    }
    pairs = {
        "q25": {"a": "constrained", "wins": 7, "pairs": 9},
        "feasible_permille": {"a": "constrained", "wins": 9, "pairs": 9},
    }
    c = claims(t1, two, {}, {}, given=given, pairs=pairs)
    assert c["a"]["verdict"] == "inconclusive"  # the problem-only CI excludes 0, the two-level one does not
    assert c["b"]["verdict"] == "supported"
    assert "resampling 3 × 3 model seeds and 20 problems" in c["a"]["text"]
    assert "given these trained models" in c["a"]["text"] and "[-0.100, -0.030]" in c["a"]["text"]
    assert "seed pairs favouring constrained: 7/9" in c["a"]["text"]


def test_markdown_tables_hold_the_paper_numbers():
    ours = {"tabletop": {"constrained": {"mean": 1.0, "std": 2.0, "q25": 0.0001, "feasible_permille": 12.5}}}
    md1 = markdown_table1(ours, ["tabletop", "twocar"])
    assert "| Tabletop | Constr. Diff. | ours | 1.00 ± 2.00 | 1.0e-04 | 12.5‰ |" in md1
    assert "4.80 ± 5.61" in md1 and "58.3‰" in md1 and "545.66 ± 294.71" in md1 and "353.96" in md1
    md2 = markdown_table2(
        {
            "twocar": {
                "uniform": {
                    "n": 10,
                    "n_converged": 5,
                    "converged_rate": 0.5,
                    "time_mean": 0.02069,
                    "time_std": 0.0022,
                    "time_q25": 0.01944,
                    "time_median": 0.020655,
                }
            }
        },
        ["twocar"],
    )
    # ours to 0.1 ms, the paper's as printed
    assert "| Two-car | Uniform | ours | 0.0207 ± 0.0022 | 0.0194 | 0.0207 | 5/10 (50 %) |" in md2
    assert "46.17 ± 20.63" in md2 and "43.54" in md2
    for name in ("tabletop", "twocar"):  # each built-in problem carries the paper's numbers of both tables
        assert set(paper_table(name, 1)) == set(paper_table(name, 2)) == {"constrained", "vanilla", "uniform"}
    assert paper_table("no_such_problem", 1) == {}


def test_per_seed_and_term_tables():
    summary = {
        "tabletop": {
            "vanilla": {
                "per_seed": {
                    "0": {"mean": 2.0, "std": 1.0, "q25": 0.5, "median": 1.5, "feasible_permille": 10.0},
                    "1": {"mean": 3.0, "std": 2.0, "q25": 0.25, "median": 2.5, "feasible_permille": 0.0},
                },
                "terms": {"goal": 0.125, "obstacle": 2.375},
            },
            "uniform": {"per_seed": None, "terms": None},
        }
    }
    md = markdown_seeds_terms(summary, ["tabletop", "twocar"])
    assert "| Diffusion | 0 | 2.00 ± 1.00 | 0.50 | 1.50 | 10.0‰ |" in md
    assert "| Diffusion | 1 | 3.00 ± 2.00 | 0.25 | 2.50 | 0.0‰ |" in md
    assert "| Method | mean V_goal | mean V_obstacle |" in md and "| Diffusion | 0.125 | 2.375 |" in md
    assert "Uniform" not in md and "Two-car" not in md  # nothing to show: no rows


ALL_ARMS = (
    "constrained",
    "vanilla",
    "uniform",
    "nearest",
    "constrained_proj",
    "vanilla_proj",
    "uniform_proj",
    "nearest_proj",
    "constrained_guided",
    "vanilla_guided",
    "constrained_guided_proj",
    "vanilla_guided_proj",
)


def _fake_project(root: Path, params: dict) -> None:
    """Schema-correct data, samples, warm starts and GT curves for every problem of params."""
    rng = np.random.default_rng(0)
    for k, name in enumerate(params["problems"]):
        problem = get_problem(name, **params["problem"][name])
        sp, wp = params["sample_sizes"][name], params["warmstart"][name]
        inst = split_instances(problem, seed=0, n_train=2, n_val=1, n_test=sp["n_test_problems"])
        write_parquet(instances_table(problem, inst), root / "data" / name / "problems.parquet")
        test = pd.read_parquet(root / "data" / name / "problems.parquet").query("split == 'test'")
        ids, p = test.problem_id.to_numpy(), params_from_table(problem, test)
        n = sp["n_samples"]
        arms_v = (
            ("constrained", 0.05, 0.4),
            ("vanilla", 1.0, 0.05),
            ("uniform", 30.0, 0.0),
            ("nearest", 0.5, 0.2),
            ("constrained_proj", 1e-4, 0.9),
            ("vanilla_proj", 1e-3, 0.8),
            ("uniform_proj", 1e-2, 0.5),
            ("nearest_proj", 1e-3, 0.7),
            ("constrained_guided", 1e-3, 0.7),
            ("vanilla_guided", 1e-2, 0.6),
            ("constrained_guided_proj", 1e-5, 0.95),
            ("vanilla_guided_proj", 1e-4, 0.85),
        )
        for (method, scale, p0), split in itertools.product(arms_v, ("val", "test")):
            seeded = method not in ("uniform", "uniform_proj", "nearest", "nearest_proj")
            for seed in params["seeds"] if seeded else [0]:
                x = problem.random_guesses(rng, len(ids) * n)
                table = samples_table(problem, x, p, ids, n_samples=n, method=method, model_seed=seed)
                # real x and schema; V replaced by draws whose level depends on the method (some exactly 0)
                terms = [c for c in table.column_names if c.startswith("v_")]
                v = rng.exponential(scale, (len(x), len(terms))) * (rng.random((len(x), 1)) >= p0)
                for j, c in enumerate(terms):
                    table = table.set_column(table.column_names.index(c), c, pa.array(v[:, j]))
                table = table.set_column(table.column_names.index("violation"), "violation", pa.array(v.sum(1)))
                fname = f"{method}-{seed}" if seeded else method
                write_parquet(table, root / "samples" / split / name / f"{fname}.parquet")
                cost = {
                    "sample_time_per_sample_s": 0.01,
                    "extra_time_per_sample_s": 0.002,
                    "extra_cost_ratio": 0.2,
                    "tf_rel_change_mean": 0.02,
                    "control_rms_change": 0.1,
                }
                write_json(cost, root / "metrics" / "sample" / split / name / f"{fname}.json")
        every = pd.read_parquet(root / "data" / name / "problems.parquet").problem_id.to_numpy()
        attempts = pd.DataFrame({"problem_id": every, "success": True, "violation": 0.0, "objective": 3.0})
        write_parquet(pa.Table.from_pandas(attempts, preserve_index=False), root / "data" / name / "attempts.parquet")
        rows = []
        for method, t0 in (("constrained", 1.0), ("vanilla", 1.05), ("uniform", 20.0), ("nearest", 2.0)):
            m = len(params["seeds"]) * wp["n_problems"] * wp["n_samples"]
            conv = np.arange(m) > 0  # one failed run per method
            solve = t0 * rng.uniform(0.8, 1.2, m)
            obj = np.where(conv, 3.0 * (1 + rng.exponential(0.01, m)), np.nan)
            rows.append(
                pd.DataFrame(
                    {
                        "problem_id": np.resize(ids[: wp["n_problems"]], m),
                        "method": method,
                        "model_seed": np.repeat(params["seeds"], m // len(params["seeds"])),
                        "sample_idx": np.arange(m) // wp["n_problems"] % wp["n_samples"],
                        "solve_order": np.arange(m),
                        "converged": conv,
                        "status": np.where(conv, "Solve_Succeeded", "Failed"),
                        "iterations": rng.integers(5, 50, m),
                        "solve_cpu_s": solve,
                        "solve_wall_s": solve,
                        "sample_time_s": 0.0 if method == "uniform" else 0.01,
                        "objective": obj,
                        "violation": 0.0,
                        "best_known": 3.0,
                    }
                )
            )
        warm = pd.concat(rows, ignore_index=True)
        warm = warm.assign(total_time_s=warm.sample_time_s + warm.solve_wall_s, rel_objective=warm.objective / 3.0 - 1)
        write_parquet(
            pa.Table.from_pandas(warm, preserve_index=False), root / "tables" / "test" / name / "warmstart.parquet"
        )
        t = np.arange(0, 500, 50)
        mean = 0.01 * (k + 1) * np.exp(t / 100)
        curve = pd.DataFrame(
            {
                "t": t,
                "mean": mean,
                "sd": mean,
                "ci_lo": 0.9 * mean,
                "ci_hi": 1.1 * mean,
                "q025": 0.2 * mean,
                "q25": 0.5 * mean,
                "median": mean,
                "q975": 3 * mean,
                "mean_goal": mean / 2,
                "mean_obstacle": mean / 2,
            }
        )
        write_parquet(pa.Table.from_pandas(curve, preserve_index=False), root / "gt" / name / "curve.parquet")


def _run_stage(monkeypatch, script: str, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", [script, *args])
    runpy.run_path(str(STAGES / script), run_name="__main__")


def _finite_leaves(d, path=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _finite_leaves(v, f"{path}{k}.")
        else:
            yield f"{path}{k}", v


@pytest.mark.slow
def test_evaluate_and_report_stages_end_to_end(tmp_path, monkeypatch):
    params = render_profile("smoke")
    params["evaluate"]["bootstrap"] = 100
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    _fake_project(tmp_path, params)
    monkeypatch.chdir(tmp_path)
    for name, split in itertools.product(params["problems"], ("val", "test")):
        _run_stage(monkeypatch, "evaluate.py", "--problem", name, "--split", split)
        out = tmp_path / "tables" / split / name
        t1 = json.loads((out / "table1.json").read_text())
        assert set(t1["table1"]) == set(ALL_ARMS)
        assert set(t1["refined"]) == {
            "constrained_proj_vs_uniform_proj",
            "constrained_proj_vs_vanilla_proj",
            "constrained_proj_vs_constrained",
            "vanilla_proj_vs_uniform_proj",
            "vanilla_proj_vs_vanilla",
            "uniform_proj_vs_uniform",
            "constrained_proj_vs_nearest_proj",
            "vanilla_proj_vs_nearest_proj",
            "nearest_proj_vs_uniform_proj",
            "nearest_proj_vs_nearest",
            "constrained_guided_vs_uniform_proj",
            "constrained_guided_vs_vanilla_guided",
            "constrained_guided_vs_constrained",
            "constrained_guided_vs_constrained_proj",
            "vanilla_guided_vs_vanilla",
            "constrained_guided_proj_vs_uniform_proj",
            "constrained_guided_proj_vs_vanilla_guided_proj",
            "constrained_guided_proj_vs_constrained_proj",
            "constrained_guided_proj_vs_constrained_guided",
            "vanilla_guided_proj_vs_vanilla_guided",
        }
        assert t1["refined"]["constrained_proj_vs_constrained"]["feasible_permille"]["estimate"] > 0
        assert t1["objective"]["constrained_proj"]["n_feasible_scored"] > 0
        assert set(t1["bootstrap"]) == set(t1["bootstrap_given_models"]) == {"q25", "feasible_permille"}
        assert t1["bootstrap"]["q25"]["resampled"] == "seeds+problems" and t1["split"] == split
        assert t1["bootstrap_given_models"]["q25"]["resampled"] == "problems"
        assert t1["seed_pairs"]["q25"]["pairs"] == len(params["seeds"]) ** 2
        csv = pd.read_csv(out / "table1.csv")
        assert csv.method.tolist() == list(ALL_ARMS) and T1_KEYS <= set(csv.columns)
        assert (out / "violation_cdf.png").stat().st_size > 0
        assert (out / "violation_hist.png").stat().st_size > 0
        head = json.loads((tmp_path / "metrics/headline" / split / f"{name}.json").read_text())
        assert set(head) == {"constrained", "vanilla", "delta", "refined_feasible_permille"}
        assert set(head["delta"]) == {"q25", "feasible_permille"}
        assert set(head["delta"]["q25"]) == {"lo", "hi"}  # the estimate is the arms' difference beside it
        assert head["constrained"]["q25"] == t1["table1"]["constrained"]["pooled"]["q25"]
        refined_head = {
            "constrained_proj",
            "uniform_proj",
            "nearest_proj",
            "constrained_guided",
            "constrained_guided_proj",
        }
        assert set(head["refined_feasible_permille"]) == refined_head  # not those built on vanilla
        q = pd.read_csv(out / "violation_log10_quantiles.csv")
        assert list(q.columns) == ["level", *ALL_ARMS] and q.level.iloc[-1] == 1.0
        assert (q.drop(columns="level").diff().iloc[1:] >= 0).all().all()  # quantiles rise with the level
    _run_stage(monkeypatch, "report.py")

    summary = json.loads((tmp_path / "reports" / "summary.json").read_text())
    problems = list(params["problems"])
    assert (
        set(summary)
        == {
            "profile",
            "machine",
            "bootstrap",
            "bootstrap_given_models",
            "seed_pairs",
            "trained",
            "candidates",
            "val",
            "claims",
            "sampling",
            "table3",
            "timing",
            *problems,
        }
        and summary["profile"] == "smoke"
    )
    assert summary["table3"] == {}  # this fake project ran no time_to_solution stage
    assert summary["machine"]["machine.isa"] and summary["machine"]["machine.cpu"]  # where its timings were taken
    t2_head = json.loads((tmp_path / "metrics/headline/table2.json").read_text())
    assert t2_head == {
        p: {m: summary[p][m]["table2"]["time_median"] for m in ("constrained", "vanilla")} for p in problems
    }
    for name in problems:
        assert set(summary[name]) == set(ALL_ARMS)
        for d in [summary[name][m] for m in ("constrained", "vanilla", "uniform", "nearest")]:  # with warm starts
            assert (
                set(d) == {"table1", "table2", "per_seed", "terms"}
                and set(d["table1"]) == T1_KEYS
                and set(d["table2"]) == T2_KEYS
            )
            n_runs = (
                len(params["seeds"]) * params["warmstart"][name]["n_problems"] * params["warmstart"][name]["n_samples"]
            )
            assert d["table2"]["n"] == n_runs and d["table2"]["n_converged"] == n_runs - 1
        assert set(summary["candidates"][name]["constrained"]) == {"1"}  # k = 5, 10 exceed the smoke n_samples
        assert summary["val"][name]["split"] == "val"
        b = summary["bootstrap"][name]
        assert set(b) == set(summary["bootstrap_given_models"][name]) == {"q25", "feasible_permille", "time_median"}
        assert set(b["time_median"]) == {
            "constrained_vs_uniform",
            "constrained_vs_vanilla",
            "constrained_vs_nearest",
            "vanilla_vs_uniform",
            "vanilla_vs_nearest",
            "nearest_vs_uniform",
        }
        assert b["time_median"]["constrained_vs_nearest"]["hi"] < 0  # nearest is 2x slower here
        assert set(summary["claims"][name]) == set("abcd")
        assert set(summary["sampling"][name]["claims"]) == set("efg")
        assert summary["sampling"][name]["claims"]["e"]["verdict"] in ("supported", "not supported")
        assert summary["sampling"][name]["cost"]["constrained_proj"]["extra_cost_ratio"] == pytest.approx(0.2)
        assert summary["sampling"][name]["cost"]["constrained_guided"]["extra_cost_ratio"] == pytest.approx(0.2)
        assert summary["claims"][name]["c"]["verdict"] == "supported"  # uniform is 20x slower
        assert summary[name]["constrained"]["table1"]["q25"] < summary[name]["vanilla"]["table1"]["q25"]
        warmed = {m: summary[name][m] for m in ("constrained", "vanilla", "uniform", "nearest")}
        for key, v in _finite_leaves({"t": warmed, "b": b}):
            if not isinstance(v, str):
                assert isinstance(v, (int, float)) and math.isfinite(v), key
    md = (tmp_path / "reports" / "report.md").read_text()
    for text in (
        "## Table 1",
        "## Table 2",
        "## Claims",
        "| Problem | Method | Source | Mean(±STD) | 25%-Quantile |",
        "Feasible Ratio",
        "4.80 ± 5.61",
        "19.32 ± 14.70",
        "(a) constrained has a lower",
        "(d) constrained",
        "Table 2 taken apart",
        "A batch of k candidates",
        "How the recipe was decided",
        "given these trained models",
        "seed pairs favouring constrained",
        "## Beyond the paper: constraint handling at sampling time",
        "| Tabletop | Constr. Diff. + proj. |",
        "| Tabletop | Constr. Diff. + guid. |",
        "The arms *+ guid.* instead move the mean",
        "(f) *constrained_proj beats uniform_proj",
        "| Tabletop | Nearest neighbour | ours |",
        "| Tabletop | Nearest neighbour + proj. |",
        "### Each arm against the arms it is compared with",
        "| Tabletop | Constr. Diff. + proj. − Nearest neighbour + proj. |",
        "| Tabletop | Constr. Diff. − Nearest neighbour | — | — |",
        "| tabletop | nearest |",
        "| tabletop | Δ constrained − nearest, 95 % CI |",
        "| tabletop | Δ constrained_proj − nearest_proj, 95 % CI |",
    ):
        assert text in md
    kinds = ("samples", "projected_samples", "guided_samples", "violation_cdf", "solve_time_cdf")
    figs = [f"{n}_{kind}.png" for n in problems for kind in kinds] + ["gt_curves.png"]
    for f in figs:
        assert (tmp_path / "reports" / "figures" / f).stat().st_size > 0 and f"](figures/{f})" in md


def test_markdown_trained_rows_by_hand_and_no_section_without_other_trained_arms():
    def boot(a, b, est, lo, hi):
        return {"a": a, "b": b, "estimate": est, "lo": lo, "hi": hi}

    trained = {
        "twocar": {
            "constrained_x0_vs_vanilla": {
                "q25": boot("constrained_x0", "vanilla", -0.5, -0.8, -0.25),
                "feasible_permille": boot("constrained_x0", "vanilla", 2.0, -1.0, 5.0),
                "seed_pairs_q25": {"wins": 9, "pairs": 9},
            }
        },
        "tabletop": {},
    }
    lines = markdown_trained(trained, ["tabletop", "twocar"])
    row = [line for line in lines if line.startswith("| Two-car")]
    assert len(row) == 1 and "Constr. Diff. (x0 term) − Diffusion" in row[0]
    assert "| -0.500 [-0.800, -0.250] | 2.0 [-1.0, 5.0] | 9 / 9 |" in row[0]
    assert markdown_trained({"tabletop": {}, "twocar": {}}, ["tabletop", "twocar"]) == []
