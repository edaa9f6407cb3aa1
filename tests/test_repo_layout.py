"""Git sees exactly what it should: cached DVC outputs are ignored, cache: false metrics and plots are not."""

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CACHED = [
    "data/tabletop/solutions.parquet",
    "models/twocar/vanilla-0.pt",
    "samples/val/tabletop/uniform.parquet",
    "samples/test/twocar/nearest_proj.parquet",
    "gt/tabletop/curve.parquet",
    "gt/twocar/corruption.png",
    "plots/train/tabletop/vanilla-0.png",
    "tables/test/tabletop/table1.csv",
    "tables/val/twocar/violation_cdf.png",
    "tables/test/twocar/warmstart.parquet",
    "tables/test/twocar/time_to_solution.parquet",
    "checkpoints/tabletop/vanilla-0.pt",
]
GIT_TRACKED = [
    "tables/test/tabletop/table1.json",
    "tables/val/twocar/table1.json",
    "metrics/sample/val/twocar/constrained-2.json",
    "metrics/sample/test/tabletop/nearest.json",
    "metrics/train/tabletop/vanilla-0.json",
    "metrics/train/twocar/vanilla-1.csv",
    "gt/tabletop/curve.csv",
    "reports/summary.json",
    "reports/report.md",  # the report in git: a reader sees it on the forge without running anything
    "reports/figures/gt_curves.png",
    "metrics/generate/twocar_timings.parquet",
    "metrics/headline/time_to_solution_tabletop.json",
    "tables/test/twocar/time_to_solution.json",
    "plots/time_to_solution/tabletop.png",
    "dvc.lock",
]


def ignored(path: str) -> bool:
    r = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT)
    return r.returncode == 0


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout")
def test_cached_outputs_are_git_ignored_and_metrics_are_not():
    assert [p for p in CACHED if not ignored(p)] == []
    assert [p for p in GIT_TRACKED if ignored(p)] == []
