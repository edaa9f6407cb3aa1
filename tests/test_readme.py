"""The README is short, its headline numbers are reports/summary.json's, and the project never narrates its work."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from trajdiff.report import headline
from trajdiff.report.headline import END, START, render_headline, replace_block, with_headline
from trajdiff.report.table3 import load_table3

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = json.loads((ROOT / "reports" / "summary.json").read_text(encoding="utf-8"))
README = (ROOT / "README.md").read_text(encoding="utf-8")
TABLE3 = load_table3(list(SUMMARY["claims"]), ROOT)  # the time_to_solution stages' committed outputs
# A numbered work period (the word for a work period followed by its number) has no place in the project's files.
PERIOD = "session"  # the examples below are assembled, so that this file does not name one itself
WORK_PERIOD = re.compile(r"\bsessions? \d", re.IGNORECASE)
SCANNED = ("README.md", "docs", "profiles", "src", "stages", "benchmarks")
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".cfg", ".txt"}


def _block(text: str) -> str:
    return text[text.index(START) : text.index(END) + len(END)]


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_readme_headline_block_is_rendered_from_the_committed_summary():
    assert README.count(START) == 1 and README.count(END) == 1
    assert _block(README) == render_headline(SUMMARY, TABLE3), "README headline is stale: run `make readme`"


def test_a_changed_number_changes_the_block_and_fails_the_check(tmp_path):
    changed = copy.deepcopy(SUMMARY)
    arm = changed["tabletop"]["constrained"]["table1"]
    arm["feasible_permille"] += 0.1  # one printed digit (107.2 -> 107.3)
    assert render_headline(changed) != render_headline(SUMMARY)
    changed["twocar"]["uniform_proj"]["table2"]["time_median"] += 1e-3  # Table 2's and the projection's numbers too
    new = render_headline(changed, TABLE3)
    assert "107.3 (58.3)" in new and "0.0186" in new
    # the command line refreshes a README copy, and --check fails on the stale one
    (tmp_path / "summary.json").write_text(json.dumps(changed), encoding="utf-8")
    readme = tmp_path / "README.md"
    readme.write_text(README, encoding="utf-8")
    args = ["--readme", str(readme), "--summary", str(tmp_path / "summary.json"), "--tables-root", str(ROOT)]
    assert headline.main([*args, "--check"]) == 1
    assert readme.read_text(encoding="utf-8") == README
    assert headline.main(args) == 0
    assert _block(readme.read_text(encoding="utf-8")) == new
    assert headline.main([*args, "--check"]) == 0


def test_a_change_below_the_printed_rounding_leaves_the_block():
    changed = copy.deepcopy(SUMMARY)
    changed["tabletop"]["constrained"]["table1"]["feasible_permille"] += 1e-6
    assert render_headline(changed) == render_headline(SUMMARY)


def test_headline_tables_have_at_most_8_rows():
    tables, rows = [], 0
    for line in render_headline(SUMMARY, TABLE3).splitlines():
        if line.startswith("|"):
            rows += 1
        elif rows:
            tables.append(rows - 2)  # header and separator
            rows = 0
    assert len(tables) >= 3 and max(tables) <= 8, tables


def test_replace_block_needs_both_markers():
    with pytest.raises(ValueError):
        replace_block("no markers here", "x")
    assert replace_block(f"a {START} old {END} b", "NEW") == "a NEW b"


def test_report_gets_the_block_before_its_first_section():
    md = with_headline("# title\n\nintro\n\n## Table 1\n\nrows", SUMMARY)
    assert md.index(START) < md.index("## Table 1") and md.startswith("# title\n\nintro\n")
    assert _block(md) == render_headline(SUMMARY)


def test_readme_is_at_most_200_lines():
    assert len(README.splitlines()) <= 200


def _project_files():
    for name in SCANNED:
        path = ROOT / name
        files = [path] if path.is_file() else sorted(path.rglob("*"))
        for f in files:
            if f.is_file() and f.suffix in TEXT_SUFFIXES and not any(".egg-info" in p for p in f.parts):
                yield f


def test_no_project_file_names_a_numbered_work_period():
    hits = [
        f"{f.relative_to(ROOT)}:{i}: {line.strip()}"
        for f in _project_files()
        for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
        if WORK_PERIOD.search(line)
    ]
    assert hits == []


def test_the_work_period_pattern_catches_what_it_should():
    assert WORK_PERIOD.search(f"measured in {PERIOD} 10") and WORK_PERIOD.search(f"{PERIOD.title()}s 8-10 saw")
    assert not WORK_PERIOD.search("scope='session'") and not WORK_PERIOD.search("start_new_session=True")


def test_every_link_to_a_decision_names_a_heading_of_docs_decisions():
    anchors = {
        _slug(line[3:]) for line in (ROOT / "docs" / "decisions.md").read_text().splitlines() if line.startswith("## ")
    }
    links = {
        (f.relative_to(ROOT).as_posix(), m.group(1))
        for f in _project_files()
        for m in re.finditer(r"decisions\.md#([\w\-]+)", f.read_text(encoding="utf-8", errors="replace"))
    }
    assert links, "the profiles link their decisions"
    assert sorted((f, a) for f, a in links if a not in anchors) == []


def test_table3_joins_the_headline_when_the_summary_has_it():
    assert "Table 3" not in render_headline({k: v for k, v in SUMMARY.items() if k != "table3"}, {})
    arm = {"t_first_feasible_s": 0.012, "t_within_1pct_s": 0.0305, "gap_at_20ms": None, "gap_at_50ms": 0.004}
    head = {
        "constrained": arm,
        "nearest": {**arm, "t_within_1pct_s": None, "gap_at_50ms": 0.0125},
        "best_learned": "constrained",
        "best_baseline": "nearest",
        "ratio_within_1pct": {"estimate": 0.5, "lo": 0.25, "hi": 0.75},
        "k": 4,
        "machine": {"machine.cpu": "X", "machine.isa": "AMX", "machine.cores": "2"},
    }
    block = render_headline(copy.deepcopy(SUMMARY), {"twocar": head})
    assert block == render_headline({**SUMMARY, "table3": {"twocar": head}})  # the report stage's summary key
    assert "| test arm | twocar: first feasible / within 1 % ms | twocar: gap at 50 ms |" in block
    assert "| constrained | 12.0 / 30.5 | 0.40 % |" in block and "| nearest | 12.0 / never | 1.25 % |" in block
    ratio_row = "| best learned / best baseline, within 1 %, 95 % CI | constrained / nearest: 0.50× [0.25, 0.75] |  |"
    assert ratio_row in block
    assert block.index("Table 3") < block.index("**The claims**") and "measured on X (AMX, 2 cores)" in block
