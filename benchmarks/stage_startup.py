"""Benchmark: a stage process's start-up, taken apart: the interpreter, each stage script's imports, the heavy
libraries alone (torch, MLflow, pandas, matplotlib), and the run set-up of `stage_run` (deferred, as a stage logs
with the project's sqlite store, and live: MLflow imported and the store opened), each in fresh processes,
interleaved, min and median of --repeats. With --baseline <checkout> the same rows run on another
checkout's stages/ and src/ in the same run (paired: this checkout, then the baseline, per repeat).

    .venv/bin/python benchmarks/stage_startup.py --repeats 5
    git worktree add /tmp/base 3be7969 && .venv/bin/python benchmarks/stage_startup.py --baseline /tmp/base

Where the stage's own log says `start-up X s` (trajdiff.infra.tracking.stage_run: process start to its work),
this splits X into what each part costs alone.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = (
    "generate",
    "gt_violation",
    "train",
    "register",
    "sample",
    "warmstart",
    "time_to_solution",
    "evaluate",
    "report",
)
# Each probe runs in a fresh interpreter and prints the seconds since that process started (/proc/self/stat).
AGE = (
    "import os\n"
    "def age():\n"
    "    start = int(open('/proc/self/stat').read().rsplit(')', 1)[1].split()[19])\n"
    "    return float(open('/proc/uptime').read().split()[0]) - start / os.sysconf('SC_CLK_TCK')\n"
)
LIBRARIES = {
    "interpreter": "pass",
    "import torch": "import torch",
    "import mlflow": "import mlflow",
    "import pandas": "import pandas",
    "import matplotlib.pyplot": "import matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot",
}
RUN_SETUP = (
    "import time\n"
    "import torch  # noqa: F401 - as in a stage: its imports come first (the machine tags read torch's versions)\n"
    "try:\n"
    "    from trajdiff.infra.tracking import stage_run\n"
    "except ImportError:  # a checkout from before the library's subpackages\n"
    "    from trajdiff.tracking import stage_run\n"
    "t0 = time.perf_counter()\n"
    "with stage_run('probe', profile='smoke', params={'a': 1}, problem='tabletop'):\n"
    "    t1 = time.perf_counter()\n"
    "print(t1 - t0)\n"
    "try:  # a deferred run: wait for its flusher here, so that it does not slow the next probe\n"
    "    from trajdiff.infra.tracking import flush_pending\n"
    "    flush_pending()\n"
    "except ImportError:  # a checkout from before deferred logging: its run is in the store already\n"
    "    pass\n"
)
# The same, logged live (the register stage; every stage before deferred logging, or with a remote store).
RUN_SETUP_LIVE = "import os\nos.environ['TRAJDIFF_MLFLOW_LOGGING'] = 'direct'\n" + RUN_SETUP


def _probe(code: str, *, root: Path, store: Path) -> float:
    """Seconds a fresh process took: its age at the end of `code` (or what `code` prints, for RUN_SETUP)."""
    env = {**os.environ, "PYTHONPATH": str(root / "src"), "MLFLOW_TRACKING_URI": f"sqlite:///{store}/mlflow.db"}
    env.update(TRAJDIFF_PIPELINE_ID="startup-benchmark", MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    body = code if code in (RUN_SETUP, RUN_SETUP_LIVE) else f"{AGE}{code}\nprint(age())\n"
    out = subprocess.run([sys.executable, "-c", body], cwd=root, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"probe failed in {root}:\n{body}\n{out.stderr[-2000:]}")
    return float(out.stdout.strip().splitlines()[-1])


def stage_import(stage: str) -> str:
    """Import a stage script's module (its imports run, its main does not)."""
    return f"import runpy\nrunpy.run_path('stages/{stage}.py', run_name='startup_probe')"


def rows(stages) -> dict[str, str]:
    return {
        **LIBRARIES,
        **{f"stage {s}: imports": stage_import(s) for s in stages},
        "stage_run set-up": RUN_SETUP,
        "stage_run set-up, live": RUN_SETUP_LIVE,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", type=Path, help="another checkout (its stages/ and src/), measured in the same run")
    ap.add_argument("--stages", nargs="*", default=list(STAGES))
    args = ap.parse_args()
    roots = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    times: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as store:
        for _ in range(args.repeats):
            for name, code in rows(args.stages).items():
                for label, root in roots.items():
                    times.setdefault((name, label), []).append(_probe(code, root=root, store=Path(store)))
    from trajdiff.infra.machine import cpu_info, isa_level

    info = cpu_info()
    print(f"# {info['cpu']}, {info['cores']} cores, {isa_level()}; seconds, min / median of {args.repeats}")
    head = "".join(f" | {label} min / median" for label in roots) + (" | median ratio" if len(roots) > 1 else "")
    print(f"| probe{head} |")
    print("|---" * (1 + len(roots) + (len(roots) > 1)) + "|")
    for name in rows(args.stages):
        cells = [f"{min(times[name, k]):.2f} / {statistics.median(times[name, k]):.2f}" for k in roots]
        if len(roots) > 1:
            cells.append(f"{statistics.median(times[name, 'this']) / statistics.median(times[name, 'baseline']):.2f}")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
