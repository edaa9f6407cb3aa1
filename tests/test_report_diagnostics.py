"""The report's training diagnostics: last-quarter means by hand, seeds averaged, runs without rows left out."""

import math

from trajdiff.diffusion.diagnostics import bucket_labels, diag_columns
from trajdiff.report.term_diagnostics import diagnostics_section, read_diag, tail_means, term_arms


def _write(path, rows):
    cols = diag_columns()
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(cols)] + [",".join(str(r.get(c, 0.0)) for c in cols) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def _row(step, ratio, g):
    return {"step": step, "g_ratio": g, **{f"ratio_{b}": ratio for b in bucket_labels()},
            **{f"g_ratio_{b}": g for b in bucket_labels()}, **{f"mu_{b}": 1.0 for b in bucket_labels()}}  # fmt: skip


def test_tail_means_take_the_last_quarter_and_skip_nan():
    rows = [{"a": float(i)} for i in range(8)]  # the last quarter: rows 6 and 7
    assert tail_means(rows, ["a"]) == {"a": 6.5}
    rows[7]["a"] = math.nan  # a bucket without rows in that window
    assert tail_means(rows, ["a"]) == {"a": 6.0}
    assert math.isnan(tail_means([{"a": math.nan}], ["a"])["a"]) and math.isnan(tail_means([], ["a"])["a"])


def test_the_section_averages_the_seeds_and_draws_the_first(tmp_path):
    metrics = tmp_path / "metrics"
    _write(metrics / "twocar" / "constrained-0_diag.csv", [_row(100, 9.0, 9.0), _row(200, 1.0, 0.5)] * 2)
    _write(metrics / "twocar" / "constrained-1_diag.csv", [_row(100, 3.0, 0.25)])
    _write(metrics / "tabletop" / "constrained-0_diag.csv", [])  # header only: no diagnostic step came
    lines, figs = diagnostics_section(["tabletop", "twocar"], ["vanilla", "constrained"], [0, 1], tmp_path / "fig",
                                      metrics=metrics)  # fmt: skip
    rows = [x for x in lines if x.startswith("| twocar")]
    assert len(rows) == 1 and not any(x.startswith("| tabletop") for x in lines)
    # seed 0's last quarter is its last row (1.0, 0.5); seed 1 has one row (3.0, 0.25): means 2.0 and 0.375
    assert rows[0] == "| twocar | constrained | 2 | 2.00 / 2.00 / 2.00 / 2.00 | 0.375 / 0.375 / 0.375 / 0.375 | 0.375 |"
    (path,) = figs.values()
    assert path.stat().st_size > 5000 and read_diag(metrics / "tabletop" / "constrained-0_diag.csv") == []
    assert diagnostics_section(["tabletop"], ["vanilla"], [0], tmp_path / "fig", metrics=metrics) == ([], {})
    assert term_arms(["vanilla", "constrained_x0", "constrained"]) == ["constrained", "constrained_x0"]
