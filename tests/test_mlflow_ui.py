"""The MLflow UI over a real pipeline's store: REST API and a headless-Chromium render."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.request

import pytest
from conftest import BIN, ROOT

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _api(base: str, path: str, body: dict | None = None) -> dict:
    req = urllib.request.Request(
        base + path,
        data=None if body is None else json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=30) as resp:
        return json.loads(resp.read())


@pytest.fixture(scope="module")
def ui(project, tmp_path_factory):
    """`mlflow ui` on a free loopback port over the e2e project's store; stopped by its PID."""
    port = _free_port()
    log = tmp_path_factory.mktemp("ui") / "server.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [
                str(BIN / "mlflow"),
                "ui",
                "--backend-store-uri",
                project["uri"],
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--workers",
                "1",
            ],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=project["dir"],
            start_new_session=True,
        )
    base = f"http://127.0.0.1:{port}"
    t0, ok = time.time(), False
    while time.time() - t0 < 120 and proc.poll() is None:
        try:
            with urllib.request.urlopen(base + "/health", timeout=2) as r:
                ok = r.status == 200
            break
        except OSError:
            time.sleep(0.5)
    startup = time.time() - t0
    if not ok:
        os.killpg(proc.pid, signal.SIGTERM)
        pytest.fail(f"MLflow UI did not answer /health within 120 s:\n{log.read_text()[-2000:]}")
    yield {"base": base, "startup_s": startup}
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=30)


@pytest.mark.slow
def test_rest_api_shows_the_pipeline_and_its_stages(ui):
    exp = _api(ui["base"], "/api/2.0/mlflow/experiments/get-by-name?experiment_name=trajdiff")["experiment"]
    runs = _api(
        ui["base"],
        "/api/2.0/mlflow/runs/search",
        {"experiment_ids": [exp["experiment_id"]], "filter": "tags.pipeline_id = 'e2e-test'", "max_results": 500},
    )["runs"]
    tags = [{t["key"]: t["value"] for t in r["data"].get("tags", [])} for r in runs]
    parents = [r for r, t in zip(runs, tags) if t.get("kind") == "pipeline"]
    assert len(parents) == 1
    stage_runs = [(r, t) for r, t in zip(runs, tags) if t.get("kind") == "stage"]
    assert {t["stage"] for _, t in stage_runs} >= {
        "generate",
        "gt_violation",
        "train",
        "sample",
        "evaluate",
        "warmstart",
        "report",
    }
    assert all(t["mlflow.parentRunId"] == parents[0]["info"]["run_id"] for _, t in stage_runs)
    train, _ = next((r, t) for r, t in stage_runs if t["stage"] == "train")
    assert any(m["key"] == "final.l_diff" for m in train["data"]["metrics"])
    assert any(p["key"] == "train.lr" for p in train["data"]["params"])
    arts = _api(ui["base"], f"/api/2.0/mlflow/artifacts/list?run_id={train['info']['run_id']}&path=model")
    assert arts.get("files"), arts
    report, _ = next((r, t) for r, t in stage_runs if t["stage"] == "report")
    files = _api(ui["base"], f"/api/2.0/mlflow/artifacts/list?run_id={report['info']['run_id']}&path=report").get(
        "files", []
    )
    assert any(f["path"].endswith("report.md") for f in files), files
    print(f"MLflow UI answered /health after {ui['startup_s']:.1f} s")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)")
def test_experiment_page_renders_the_runs_in_chromium(ui, project, tmp_path):
    exp = _api(ui["base"], "/api/2.0/mlflow/experiments/get-by-name?experiment_name=trajdiff")["experiment"]
    url = f"{ui['base']}/#/experiments/{exp['experiment_id']}/runs"
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=1400,900",
        "--virtual-time-budget=30000",
    ]
    dom = subprocess.run([CHROMIUM, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=180).stdout
    assert "pipeline e2e-test" in dom, dom[-2000:]
    shot_dir = ROOT / "test-artifacts"
    shot_dir.mkdir(exist_ok=True)
    shot = shot_dir / "mlflow_experiment_page.png"
    subprocess.run([CHROMIUM, *flags, f"--screenshot={shot}", url], capture_output=True, timeout=180)
    assert shot.exists() and shot.stat().st_size > 10_000
