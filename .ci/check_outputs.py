"""CI check after the smoke pipeline: every expected key in reports/summary.json, and an MLflow run per stage."""

import json
import math
import sys
from pathlib import Path

import yaml
from mlflow.tracking import MlflowClient

from trajdiff.arms import present
from trajdiff.infra.tracking import EXPERIMENT, tracking_uri


def finite(obj, path=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from finite(v, f"{path}.{k}")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        if not math.isfinite(obj):
            yield path


def main() -> int:
    params = yaml.safe_load(Path("params.yaml").read_text())
    summary = json.loads(Path("reports/summary.json").read_text())
    errors = []
    for problem in params["problems"]:
        solved = params["warmstart"][problem].get("arms")  # the arms of Table 2 (None: every arm)
        for method in present(params["variants"]):
            tables = [("table1", ("mean", "std", "q25", "median", "feasible_permille"))]
            if solved is None or method in solved:
                tables.append(("table2", ("converged_rate",)))
            for table, keys in tables:
                entry = summary.get(problem, {}).get(method, {}).get(table)
                if entry is None:
                    errors.append(f"summary.json lacks {problem}.{method}.{table}")
                    continue
                errors += [f"summary.json lacks {problem}.{method}.{table}.{k}" for k in keys if k not in entry]
    errors += [
        f"non-finite value at {p}"
        for p in finite({k: v for k, v in summary.items()})
        if "table2" not in p or "converged_rate" in p
    ]
    client = MlflowClient(tracking_uri=tracking_uri())
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], filter_string="tags.kind = 'stage'", max_results=5000) if exp else []
    seen = {
        (r.data.tags.get("stage"), r.data.tags.get("problem"), r.data.tags.get("variant"), r.data.tags.get("seed"))
        for r in runs
    }
    stages = {s for s, *_ in seen}
    expected_stages = {"generate", "gt_violation", "train", "sample", "project", "warmstart", "evaluate", "report"}
    errors += [f"no MLflow run for stage {s}" for s in sorted(expected_stages - stages)]
    n_train = sum(1 for s in seen if s[0] == "train")
    expected_train = len(params["problems"]) * 2 * len(params["seeds"])
    if n_train < expected_train:
        errors.append(f"{n_train} train runs in MLflow, expected {expected_train}")
    parents = client.search_runs([exp.experiment_id], filter_string="tags.kind = 'pipeline'") if exp else []
    if not parents:
        errors.append("no pipeline parent run in MLflow")
    for e in errors:
        print("FAIL:", e)
    print(f"checked summary.json and {len(runs)} MLflow stage runs under {len(parents)} pipeline run(s)")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
