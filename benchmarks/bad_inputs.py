"""Bad inputs (issue #13's 74, and the corrupt or wrongly shaped files of #27) re-run on a tiny scratch project: does
each get a clear error (naming the file, and for a pipeline file the stage to re-run), and is nothing lost?"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from trajdiff.infra.config import render_profile  # noqa: E402

PY = sys.executable
MODEL = "models/tabletop/vanilla-0.pt"
TRAIN = ["stages/train.py", "--problem", "tabletop"]  # every (arm, seed) model of the problem
GENERATE = ["stages/generate.py", "--problem", "tabletop"]
GT = ["stages/gt_violation.py", "--problem", "tabletop"]
VAL = ["--split", "val"]  # the sample stages of val (the setup runs those of test too)
SAMPLE = ["stages/sample.py", "--problem", "tabletop", "--method", "vanilla", "--seed", "0", *VAL]  # and projection
SAMPLE_C = ["stages/sample.py", "--problem", "tabletop", "--method", "constrained", "--seed", "0", *VAL]
UNIFORM = ["stages/sample.py", "--problem", "tabletop", "--method", "uniform", *VAL]
EVALUATE = ["stages/evaluate.py", "--problem", "tabletop", "--split", "val"]
WARMSTART = ["stages/warmstart.py", "--problem", "tabletop"]
REGISTER = ["stages/register.py", "--problem", "tabletop"]
SAMPLE_T = SAMPLE[: -len(VAL)] + ["--split", "test"]
GOAL = ["--goal", "9", "9"]
OBSTACLES = ["--obstacle", "6.5", "6.5", "0.6", "--obstacle", "7.5", "5.2", "0.5", "--obstacle", "5.3", "7.6", "0.4"]
OBST4 = ["--obstacle", "8", "8", "0.3"]
SOLVE = ["-m", "trajdiff", "solve", "--problem", "tabletop", "--model", MODEL, "--samples", "2", "--png", ""]
SAMPLES = [c[: -len(VAL)] + ["--split", split] for c in (SAMPLE, SAMPLE_C, UNIFORM) for split in ("val", "test")]
SETUP = (GENERATE, GT, TRAIN, *SAMPLES, EVALUATE, WARMSTART)  # the scratch project's outputs every case starts from
TRAIN_OUTS = ("models/", "plots/train/", "metrics/train/", "checkpoints/")  # what a recovering train run rewrites
LOG_PREFIX = re.compile(r"^\d\d:\d\d:\d\d [A-Z]+ [\w.]+: ")  # setup_logging's "12:00:00 ERROR trajdiff.cli: "
OTHER_WARNING = re.compile(r"^\d\d:\d\d:\d\d WARNING (?!trajdiff|py\.warnings|__main__)")
UNTRACKED = ("mlflow.db", "mlruns/", "pwned")  # changes that are not outputs


def tiny_params() -> dict:
    """The smoke profile, smaller still: one problem, one seed, a 16-wide MLP, 100 diffusion steps, 1 epoch."""
    raw = render_profile("smoke")
    raw.update(problems=["tabletop"], seeds=[0])
    raw["generate"]["tabletop"].update(n_train=8, n_val=2, n_test=3, starts=2, test_starts=2)
    raw["sample_sizes"]["tabletop"].update(n_test_problems=3, n_samples=2, n_val_problems=2, n_val_samples=2)
    raw["warmstart"]["tabletop"].update(n_problems=2, n_samples=2)
    raw["solver"]["workers"], raw["runtime"]["threads"] = 1, 1
    raw["model"].update(mlp_width=16, mlp_blocks=1, cond_hidden=[16, 16], diffusion_steps=100)
    raw["train"].update(epochs=1, batch_size=8)
    raw["gt_violation"].update(n_points=4, n_draws=2)
    raw["projection"]["steps"] = 20
    return raw


# ---- edits: each turns a copy of the scratch project into one bad input ----------------------------------
def param(key: str, value):
    """An edit of params.yaml: set the dotted key to value."""

    def edit(proj: Path) -> None:
        raw = yaml.safe_load((proj / "params.yaml").read_text())
        *path, last = key.split(".")
        node = raw
        for part in path:
            node = node[part]
        node[last] = value
        (proj / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))

    return edit


def rename_key(old: str, new: str):
    def edit(proj: Path) -> None:
        text = (proj / "params.yaml").read_text()
        (proj / "params.yaml").write_text(text.replace(f"\n{old}:", f"\n{new}:", 1))

    return edit


def _put(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def write(rel: str, data: bytes):
    return lambda proj: _put(proj / rel, data)


def truncate(rel: str):
    """Cut a file to half its size (a copy or a download that stopped)."""
    return lambda proj: _put(proj / rel, (proj / rel).read_bytes()[: (proj / rel).stat().st_size // 2])


def zero_middle(rel: str):
    """Zero the middle third of a file: corrupt, not cut (a bad disk or copy), the size unchanged."""

    def edit(proj: Path) -> None:
        data = (proj / rel).read_bytes()
        n = len(data) // 3
        _put(proj / rel, data[:n] + bytes(n) + data[2 * n :])

    return edit


def rename_column(rel: str, old: str, new: str):
    """Rename one column of a Parquet file (a file of another version, or edited by hand)."""
    return frame(rel, lambda df: df.rename(columns={old: new}))


def remove(rel: str):
    return lambda proj: (proj / rel).unlink()


def frame(rel: str, change):
    """An edit of a Parquet file through pandas: change(df) returns the new frame."""

    def edit(proj: Path) -> None:
        import pandas as pd

        change(pd.read_parquet(proj / rel)).to_parquet(proj / rel, index=False)

    return edit


def solutions(change_x):
    """An edit of the solution vectors x of data/tabletop/solutions.parquet (change_x: list -> list)."""
    return frame("data/tabletop/solutions.parquet", lambda df: df.assign(x=[change_x(list(x)) for x in df.x]))


def model_state(change):
    """An edit of the model file's state dict (saved plainly, as a user copying a model around would)."""

    def edit(proj: Path) -> None:
        import torch

        state = torch.load(proj / MODEL, weights_only=True)
        change(state)
        torch.save(state, proj / MODEL)

    return edit


class _Payload:
    """Unpickling it creates the file `pwned`: proof that a loader ran code."""

    def __reduce__(self):
        return (open, ("pwned", "w"))


def crafted_model(proj: Path) -> None:
    import torch

    torch.save({"config": {}, "normaliser": {}, "model": {}, "ema": _Payload()}, proj / MODEL)


def stale_checkpoint(proj: Path) -> None:
    import torch

    state = torch.load(proj / MODEL, weights_only=True)
    state["extra_state"] = {"resume_key": {"params": "0" * 16, "data": "0", "curve": "none", "code": "0"}}
    (proj / "checkpoints/tabletop").mkdir(parents=True, exist_ok=True)
    torch.save(state, proj / "checkpoints/tabletop/vanilla-0.pt")


# ---- the cases ---------------------------------------------------------------------------------------------
@dataclass
class Case:
    category: str
    label: str  # the bad input, as the table shows it
    cmd: list[str]  # argv after the python interpreter, run in the case's project copy
    needle: str  # what a clear message must name (case-insensitive)
    edit: object = None
    expect: str = "error"  # "recover": exit 0 with a warning naming `needle` (or none when needle is "")
    writes: tuple[str, ...] = ()  # paths a recovering run rewrites (prefixes)
    gone: str = ""  # a file a recovering run must have removed
    env: dict = field(default_factory=dict)
    timeout: float = 60.0
    limit_s: float | None = None  # a clear error must also come within this many seconds
    rerun: str = ""  # the stage a clear message must tell the user to re-run (dvc repro <rerun>)


P, F, S, M = "params", "files", "solve", "mlflow"
SOLS, CKPT = "data/tabletop/solutions.parquet", "checkpoints/tabletop/vanilla-0.pt"
PROBS, ATTEMPTS, CURVE = "data/tabletop/problems.parquet", "data/tabletop/attempts.parquet", "gt/tabletop/curve.parquet"
VAL_S, TEST_S = "samples/val/tabletop/vanilla-0.parquet", "samples/test/tabletop/vanilla-0.parquet"
G, V0, V0T, TR, GTS = ("generate@tabletop", "sample@tabletop-vanilla-0-val", "sample@tabletop-vanilla-0-test",
                       "train@tabletop", "gt_violation@tabletop")  # fmt: skip
SOLVE_OK = SOLVE + GOAL + OBSTACLES + OBST4  # a valid call: each solve case changes one thing
# fmt: off
CASES = [
    # 37 bad params
    Case(P, "seeds: [0, 0, 1]", UNIFORM, "seeds", param("seeds", [0, 0, 1])),
    Case(P, "seeds: [-1]", UNIFORM, "seeds", param("seeds", [-1])),
    Case(P, "model.cond_hidden: [0, 64]", TRAIN, "cond_hidden", param("model.cond_hidden", [0, 64])),
    Case(P, "model.mults: [0, 2]", TRAIN, "mults", param("model.mults", [0, 2])),
    Case(P, "sampling.ddim_steps: 1000 (> diffusion_steps)", SAMPLE, "ddim_steps", param("sampling.ddim_steps", 1000)),
    Case(P, "train.epochs: true", TRAIN, "epochs", param("train.epochs", True)),
    Case(P, "generate.tabletop.dedupe_tol: .inf", GENERATE, "dedupe_tol",
         param("generate.tabletop.dedupe_tol", float("inf"))),
    Case(P, "loss.constrained.lam: .inf", TRAIN, "lam", param("loss.constrained.lam", float("inf"))),
    Case(P, "problems: [tabletop, tabletop]", GENERATE, "problems", param("problems", ["tabletop", "tabletop"])),
    Case(P, "problems: [tabeltop] (typo)", GENERATE, "tabeltop", param("problems", ["tabeltop"])),
    Case(P, "variants: [vanila] (typo)", TRAIN, "vanila", param("variants", ["vanila"])),
    Case(P, "top-level key typo: sampleing", SAMPLE, "sampleing", rename_key("sampling", "sampleing")),
    Case(P, "unknown key train.learning_rate", TRAIN, "learning_rate", param("train.learning_rate", 1e-3)),
    Case(P, "train.lr: fast (a string)", TRAIN, "train.lr", param("train.lr", "fast")),
    Case(P, "train.batch_size: 0", TRAIN, "batch_size", param("train.batch_size", 0)),
    Case(P, "runtime.device: cuda (no GPU here)", TRAIN, "runtime.device", param("runtime.device", "cuda")),
    Case(P, "generate.tabletop.n_train: 0", GENERATE, "n_train", param("generate.tabletop.n_train", 0)),
    Case(P, "solver.workers: 0", GENERATE, "workers", param("solver.workers", 0)),
    Case(P, "solver.method: snopt", GENERATE, "solver.method", param("solver.method", "snopt")),
    Case(P, "model.denoiser: transformer", TRAIN, "denoiser", param("model.denoiser", "transformer")),
    Case(P, "sampling.guidance without tabletop", SAMPLE, "guidance", param("sampling.guidance", {"twocar": 1.0})),
    Case(P, "sampling.guidance.tabletop: .nan", SAMPLE, "guidance",
         param("sampling.guidance.tabletop", float("nan"))),
    Case(P, "sampling.sampler: ddim2", SAMPLE, "sampler", param("sampling.sampler", "ddim2")),
    Case(P, "train.precision: fp8", TRAIN, "precision", param("train.precision", "fp8")),
    Case(P, "runtime.threads: 0", TRAIN, "threads", param("runtime.threads", 0)),
    Case(P, "projection.steps: -1", SAMPLE, "projection.steps", param("projection.steps", -1)),
    Case(P, "evaluate.candidates_k: [0, 5]", EVALUATE, "candidates_k", param("evaluate.candidates_k", [0, 5])),
    Case(P, "warmstart n_problems > n_test_problems", UNIFORM, "n_problems",
         param("warmstart.tabletop.n_problems", 9)),
    Case(P, "sample_sizes n_test_problems > n_test", UNIFORM, "n_test_problems",
         param("sample_sizes.tabletop.n_test_problems", 9)),
    Case(P, "problem.tabletop.n_steps: 1", GENERATE, "n_steps", param("problem.tabletop.n_steps", 1)),
    Case(P, "problem.tabletop.radius_range: [1.0, 0.3]", GENERATE, "radius_range",
         param("problem.tabletop.radius_range", [1.0, 0.3])),
    Case(P, "train.per_problem: {tabeltop: ...} (typo)", TRAIN, "tabeltop",
         param("train.per_problem", {"tabeltop": {"epochs": 3}})),
    Case(P, "train.per_problem.tabletop: {epoch: 3}", TRAIN, "epoch",
         param("train.per_problem", {"tabletop": {"epoch": 3}})),
    Case(P, "problem.tabletop.implementation: nosuch_module:T", GENERATE, "nosuch_module",
         param("problem.tabletop.implementation", "nosuch_module:T")),
    Case(P, "params.yaml: YAML syntax error", TRAIN, "params.yaml",
         write("params.yaml", b"seeds: [0, 1\nproblems: tabletop\n")),
    Case(P, "params.yaml missing", TRAIN, "params.yaml", remove("params.yaml")),
    Case(P, "profile: laptop", TRAIN, "profile", param("profile", "laptop")),
    # 18 corrupt or inconsistent files
    Case(F, "solutions.parquet truncated", TRAIN, "solutions.parquet", truncate(SOLS)),
    Case(F, "problems.parquet is not Parquet", SAMPLE, "problems.parquet",
         write("data/tabletop/problems.parquet", b"id,split\n1,train\n")),
    Case(F, "solutions.parquet: NaN in x", TRAIN, "solutions.parquet", solutions(lambda x: [float("nan")] + x[1:])),
    Case(F, "solutions.parquet: no rows", TRAIN, "solutions.parquet", frame(SOLS, lambda df: df.iloc[:0])),
    Case(F, "solutions.parquet: x 10x outside the box", TRAIN, "solutions.parquet",
         solutions(lambda x: [x[0]] + [10 * u for u in x[1:]])),
    Case(F, "solutions.parquet: x of another n_steps", TRAIN, "solutions.parquet", solutions(lambda x: x[:81])),
    Case(F, "solutions.parquet: unknown problem_id", TRAIN, "problems.parquet",
         frame(SOLS, lambda df: df.assign(problem_id=df.problem_id + 10**7))),
    Case(F, "normalisation.json missing", TRAIN, "normalisation.json", remove("data/tabletop/normalisation.json")),
    Case(F, "normalisation.json not JSON", TRAIN, "normalisation.json",
         write("data/tabletop/normalisation.json", b'{"x_lo": [0.1,')),
    Case(F, "normalisation.json of another dimension", GT, "normalisation.json",
         write("data/tabletop/normalisation.json", b'{"x_lo": [0], "x_hi": [1], "y_lo": [0], "y_hi": [1]}')),
    Case(F, "model file truncated", SAMPLE, "vanilla-0.pt", truncate(MODEL)),
    Case(F, "model file: crafted pickle", SAMPLE, "vanilla-0.pt", crafted_model),
    Case(F, "model file of another problem (twocar)", SAMPLE, "twocar",
         model_state(lambda s: s["config"].update(problem="twocar"))),
    Case(F, "model of n_steps 80, params n_steps 40", SAMPLE, "n_steps", param("problem.tabletop.n_steps", 40)),
    # (a finished model's checkpoint is kept, so the path holds a new checkpoint after these: `gone` is not checked)
    Case(F, "corrupt checkpoint", TRAIN, "discarding unreadable checkpoint", write(CKPT, b"\x00garbage"), "recover",
         TRAIN_OUTS),
    Case(F, "stale .vanilla-0.pt.tmp-4242 of a killed save", TRAIN, "",
         write("checkpoints/tabletop/.vanilla-0.pt.tmp-4242", b"half"), "recover", TRAIN_OUTS,
         "checkpoints/tabletop/.vanilla-0.pt.tmp-4242"),
    Case(F, "checkpoint of other params", TRAIN, "discarding checkpoint", stale_checkpoint, "recover", TRAIN_OUTS),
    Case(F, "samples parquet truncated", EVALUATE, "vanilla-0.parquet", truncate(VAL_S), rerun=V0),
    # 19 corrupt (not cut) or wrongly shaped files, in each stage that reads them (#27): the file and its stage
    Case(F, "samples parquet: middle zeroed", EVALUATE, "vanilla-0.parquet", zero_middle(VAL_S), rerun=V0),
    Case(F, "samples parquet: violation renamed", EVALUATE, "violation", rename_column(VAL_S, "violation", "v"),
         rerun=V0),
    Case(F, "test samples parquet: middle zeroed", WARMSTART, "vanilla-0.parquet", zero_middle(TEST_S), rerun=V0T),
    Case(F, "test samples parquet: x renamed", WARMSTART, "vanilla-0.parquet", rename_column(TEST_S, "x", "xs"),
         rerun=V0T),
    Case(F, "problems.parquet: obstacles renamed (sample val)", SAMPLE, "problems.parquet",
         rename_column(PROBS, "obstacles", "obstacle"), rerun=G),
    Case(F, "problems.parquet: obstacles renamed (sample test)", SAMPLE_T, "problems.parquet",
         rename_column(PROBS, "obstacles", "obstacle"), rerun=G),
    Case(F, "problems.parquet: goal renamed (sample test)", SAMPLE_T, "goal", rename_column(PROBS, "goal", "target"),
         rerun=G),
    Case(F, "problems.parquet: goal renamed (warmstart)", WARMSTART, "goal", rename_column(PROBS, "goal", "target"),
         rerun=G),
    Case(F, "problems.parquet: split renamed (train)", TRAIN, "split", rename_column(PROBS, "split", "role"),
         rerun=G),
    Case(F, "problems.parquet: obstacles renamed (gt_violation)", GT, "obstacles",
         rename_column(PROBS, "obstacles", "obstacle"), rerun=G),
    Case(F, "problems.parquet: middle zeroed (sample)", SAMPLE, "problems.parquet", zero_middle(PROBS), rerun=G),
    Case(F, "attempts.parquet: objective renamed (evaluate)", EVALUATE, "objective",
         rename_column(ATTEMPTS, "objective", "cost"), rerun=G),
    Case(F, "attempts.parquet: middle zeroed (warmstart)", WARMSTART, "attempts.parquet", zero_middle(ATTEMPTS),
         rerun=G),
    Case(F, "solutions.parquet: x renamed (gt_violation)", GT, "solutions.parquet", rename_column(SOLS, "x", "sol"),
         rerun=G),
    Case(F, "model file: middle zeroed (sample)", SAMPLE, "vanilla-0.pt", zero_middle(MODEL), rerun=TR),
    Case(F, "model file truncated (register)", REGISTER, "vanilla-0.pt", truncate(MODEL), rerun=TR),
    Case(F, "model file of another problem (register)", REGISTER, "twocar",
         model_state(lambda s: s["config"].update(problem="twocar"))),
    Case(F, "curve.parquet: mean renamed (train)", TRAIN, "curve.parquet", rename_column(CURVE, "mean", "mu"),
         rerun=GTS),
    Case(F, "curve.parquet: middle zeroed (train)", TRAIN, "curve.parquet", zero_middle(CURVE), rerun=GTS),
    # 18 bad `trajdiff solve` arguments
    Case(S, "--goal 20 20 (off the table)", SOLVE + ["--goal", "20", "20"] + OBSTACLES + OBST4, "goal"),
    Case(S, "--goal nan 9", SOLVE + ["--goal", "nan", "9"] + OBSTACLES + OBST4, "goal"),
    Case(S, "--obstacle 5 5 0.5 (on the start)", SOLVE + GOAL + OBSTACLES + ["--obstacle", "5", "5", "0.5"], "start"),
    Case(S, "--obstacle 9 9 0.3 (on the goal)", SOLVE + GOAL + OBSTACLES + ["--obstacle", "9", "9", "0.3"], "goal"),
    Case(S, "--samples 0", SOLVE_OK + ["--samples", "0"], "--samples"),
    Case(S, "--samples -3", SOLVE_OK + ["--samples", "-3"], "--samples"),
    Case(S, "--samples 50000000 (more than memory)", SOLVE_OK + ["--samples", "50000000"], "GiB", timeout=120),
    Case(S, "--workers 0", SOLVE_OK + ["--workers", "0"], "--workers"),
    Case(S, "--obstacle 8 8 nan", SOLVE + GOAL + OBSTACLES + ["--obstacle", "8", "8", "nan"], "obstacle"),
    Case(S, "--obstacle 8 8 -0.3 (negative radius)", SOLVE + GOAL + OBSTACLES + ["--obstacle", "8", "8", "-0.3"],
         "radi"),
    Case(S, "three obstacles (tabletop has 4)", SOLVE + GOAL + OBSTACLES, "obstacles"),
    Case(S, "--problem tabeltop (typo)", SOLVE_OK + ["--problem", "tabeltop"], "tabeltop"),
    Case(S, "--model missing.pt", SOLVE_OK + ["--model", "missing.pt"], "missing.pt"),
    Case(S, "--model data/tabletop/solutions.parquet", SOLVE_OK + ["--model", SOLS], "solutions.parquet"),
    Case(S, "--model runs:/<no such run>/model/x.pt", SOLVE_OK + ["--model", "runs:/0123456789abcdef/model/x.pt"],
         "0123456789abcdef"),
    Case(S, "no --goal (tabletop needs one)", SOLVE + OBSTACLES + OBST4, "--goal"),
    Case(S, "--sampler ddim --ddim-steps 1000 (model: 100 steps)",
         SOLVE_OK + ["--sampler", "ddim", "--ddim-steps", "1000"], "ddim"),
    Case(S, "--guidance -1", SOLVE_OK + ["--guidance", "-1"], "--guidance"),
    Case(S, "--implementation nosuch_module:Mine",
         SOLVE + OBSTACLES + ["--problem", "mine", "--implementation", "nosuch_module:Mine"], "nosuch_module"),
    # 1 unreachable MLflow server (it accepts connections and never answers); target: fail within 30 s
    Case(M, "MLFLOW_TRACKING_URI: a server that never answers", GENERATE, "MLFLOW_TRACKING_URI",
         env={"MLFLOW_TRACKING_URI": "http://127.0.0.1:{port}"}, timeout=45, limit_s=30),
]
# fmt: on


# ---- running and judging ----------------------------------------------------------------------------------
def child_env(proj: Path, extra: dict) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), OMP_NUM_THREADS="1", TRAJDIFF_LOG_LEVEL="WARNING")
    env.update(MLFLOW_TRACKING_URI=f"sqlite:///{proj / 'mlflow.db'}", TRAJDIFF_PIPELINE_ID="bad-inputs")
    env.update(MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING="false", PYTHONWARNINGS="ignore::DeprecationWarning")
    return {**env, **extra}


def run(cmd: list[str], proj: Path, env: dict, timeout: float) -> tuple[int | None, str, float]:
    """(exit code or None when it timed out, stderr, seconds); a hung process group is killed."""
    t0 = time.perf_counter()
    pipe = subprocess.PIPE
    proc = subprocess.Popen([PY, *cmd], cwd=proj, env=env, stdout=pipe, stderr=pipe, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout)
        return proc.returncode, err, time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        return None, err, time.perf_counter() - t0


def snapshot(proj: Path) -> dict[str, str]:
    return {
        str(f.relative_to(proj)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(proj.rglob("*"))
        if f.is_file() and not str(f.relative_to(proj)).startswith(UNTRACKED)
    }


def message_lines(stderr: str) -> list[str]:
    """What the user is told: stderr without progress bars, and from argparse's error line on (no usage)."""
    lines = [ln.rstrip() for ln in stderr.replace("\r", "\n").splitlines()]
    lines = [ln for ln in lines if ln.strip() and "%|" not in ln and " INFO " not in ln]
    errs = [i for i, ln in enumerate(lines) if ln.startswith(("trajdiff", "usage")) and ": error:" in ln]
    return lines[errs[0] :] if errs else lines


def judge(case: Case, rc: int | None, stderr: str, secs: float, proj: Path) -> str:
    msg = message_lines(stderr)
    text = "\n".join(msg).lower()
    named = case.needle.lower() in text and (not case.rerun or f"dvc repro {case.rerun}".lower() in text)
    if rc is None:
        return "HUNG"
    if "Traceback (most recent call last)" in stderr:
        return "TRACEBACK"
    if case.expect == "recover":
        ok = rc == 0 and (named or not case.needle) and not (case.gone and (proj / case.gone).exists())
        return "CLEAR" if ok else ("UNCLEAR" if rc == 0 else "FAILED")
    if rc == 0:
        return "ACCEPTED"
    if (proj / "pwned").exists():
        return "RAN CODE"
    short = len(msg) <= 8 and sum(map(len, msg)) <= 1200
    in_time = case.limit_s is None or secs <= case.limit_s
    return "CLEAR" if named and short and in_time else "UNCLEAR"


def first_line(stderr: str) -> str:
    """The message's first line (its header's next line too), without the log prefix or other libraries' warnings."""
    msg = [LOG_PREFIX.sub("", ln) for ln in message_lines(stderr) if not OTHER_WARNING.match(ln)]
    if not msg:
        return ""
    text = msg[0] + (" " + msg[1].strip() if msg[0].endswith(":") and len(msg) > 1 else "")
    text = text.replace("|", "\\|")
    return text if len(text) <= 200 else text[:197] + "..."


def never_answers() -> socket.socket:
    """A TCP port that accepts connections (the kernel's backlog) and never answers: a hung tracking server."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    return sock


def set_up_project(base: Path) -> None:
    base.mkdir(parents=True)
    shutil.copytree(ROOT / "stages", base / "stages")
    (base / "params.yaml").write_text(yaml.safe_dump(tiny_params(), sort_keys=False))
    for cmd in SETUP:
        rc, err, secs = run(cmd, base, child_env(base, {"TRAJDIFF_LOG_LEVEL": "INFO"}), 600)
        print(f"setup: {' '.join(cmd)}: exit {rc} in {secs:.1f} s", file=sys.stderr)
        if rc != 0:
            raise SystemExit(f"setting up the scratch project failed:\n{err[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="where to write the markdown table")
    ap.add_argument("--workdir", type=Path, help="scratch directory (default: a new temporary one)")
    ap.add_argument("--only", default="", help="run only the cases whose input contains this text")
    ap.add_argument("--category", default="", help="run only the cases of this category (params, files, solve, mlflow)")
    ap.add_argument("--keep", action="store_true", help="keep each case's project copy (its stderr is kept anyway)")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bad-inputs-"))
    work.mkdir(parents=True, exist_ok=True)
    t_start, base = time.perf_counter(), work / "base"
    if not (base / MODEL).exists():
        shutil.rmtree(base, ignore_errors=True)
        set_up_project(base)
    server = never_answers()
    counts = {cat: sum(c.category == cat for c in CASES) for cat in (P, F, S, M)}
    assert counts == {P: 37, F: 37, S: 19, M: 1}, counts  # #13's 74 (37 params, 18 files, 18 solve, 1 MLflow) + #27's
    cases = [c for c in CASES if args.only in c.label and args.category in ("", c.category)]
    rows = ["| # | category | input | exit | s | first line of the message | verdict | nothing lost |"]
    rows.append("|---|---|---|---|---|---|---|---|")
    verdicts: dict[str, int] = {}
    for i, case in enumerate(cases, 1):
        proj = work / f"case{i:02d}"
        shutil.rmtree(proj, ignore_errors=True)
        shutil.copytree(base, proj)
        if case.edit:
            case.edit(proj)
        before = snapshot(proj)
        env = child_env(proj, {k: v.format(port=server.getsockname()[1]) for k, v in case.env.items()})
        rc, err, secs = run(case.cmd, proj, env, case.timeout)
        verdict = judge(case, rc, err, secs, proj)
        (work / f"case{i:02d}.stderr").write_text(err)
        after = snapshot(proj)
        lost = [k for k, h in before.items() if after.get(k) != h and not k.startswith(case.writes)]
        verdicts[verdict] = verdicts.get(verdict, 0) + 1
        rows.append(
            f"| {i} | {case.category} | {case.label.replace('|', '/')} | {'-' if rc is None else rc} | {secs:.1f} "
            f"| {first_line(err)} | {verdict} | {'yes' if not lost else 'NO: ' + ', '.join(lost)} |"
        )
        print(rows[-1], file=sys.stderr, flush=True)
        if not args.keep:
            shutil.rmtree(proj, ignore_errors=True)
    server.close()
    summary = ", ".join(f"{n} {v}" for v, n in sorted(verdicts.items()))
    text = "\n".join(rows) + f"\n\n{len(cases)} cases: {summary}; {time.perf_counter() - t_start:.0f} s in all.\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
