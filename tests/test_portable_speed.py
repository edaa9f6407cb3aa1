"""Speed choices that follow the machine: precision auto, models trained at once, machine tags, the time estimate."""

import json

import pytest
import torch

from trajdiff.diffusion.precision import AutocastModel, resolve_precision, time_precisions
from trajdiff.estimate import Calibration, stage_estimates
from trajdiff.infra.config import load_params, render_profile
from trajdiff.infra.machine import cpu_info, isa_level, machine_tags
from trajdiff.modeling.training import train_workers
from trajdiff.problems import get_problem


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJDIFF_CACHE_DIR", str(tmp_path))
    return tmp_path / "precision.json"


def fake_timer(times: dict[str, float], calls: list):
    def timer(step):
        calls.append(step)
        return dict(times)

    return timer


def test_an_explicit_precision_is_honoured_whatever_the_cpu(cache):
    for precision in ("fp32", "bf16"):
        choice = resolve_precision(precision, "cpu", native_bf16=False)
        assert (choice.precision, choice.reason) == (precision, "set in params")
    with pytest.raises(ValueError, match="fp16.*CUDA"):
        resolve_precision("fp16", "cpu")
    assert not cache.exists()


def test_auto_is_fp32_without_native_bf16_and_never_times_it(cache):
    calls = []
    choice = resolve_precision("auto", "cpu", step=lambda p: None, native_bf16=False, timer=fake_timer({}, calls))
    assert choice.precision == "fp32" and "no native bf16" in choice.reason and calls == []


def test_auto_with_native_bf16_follows_the_timed_step_and_caches_it(cache):
    calls = []
    slower = fake_timer({"fp32": 0.10, "bf16": 0.70}, calls)  # emulated bf16: 7x fp32
    choice = resolve_precision("auto", "cpu", step=print, key="k1", native_bf16=True, timer=slower)
    assert choice.precision == "fp32" and "7.00x" in choice.reason and len(calls) == 1
    faster = fake_timer({"fp32": 0.10, "bf16": 0.05}, calls)
    assert resolve_precision("auto", "cpu", step=print, key="k2", native_bf16=True, timer=faster).precision == "bf16"
    # the same key again: the cached timing decides, the step is not timed a second time
    again = resolve_precision("auto", "cpu", step=print, key="k1", native_bf16=True, timer=faster)
    assert again.precision == "fp32" and len(calls) == 2
    assert len(json.loads(cache.read_text())) == 2
    # the margin: bf16 must be below 0.9x fp32's step
    edge = fake_timer({"fp32": 0.10, "bf16": 0.095}, calls)
    assert resolve_precision("auto", "cpu", step=print, key="k3", native_bf16=True, timer=edge).precision == "fp32"
    assert resolve_precision("auto", "cpu", step=None, native_bf16=True).precision == "fp32"  # untimed: never bf16


def test_time_precisions_interleaves_after_a_warm_up_and_takes_medians():
    order = []
    assert set(time_precisions(order.append, rounds=3)) == {"fp32", "bf16"}
    assert order == ["fp32", "bf16"] * 4


def test_auto_must_be_resolved_before_autocast():
    with pytest.raises(ValueError, match="resolve_precision"):
        AutocastModel(torch.nn.Linear(2, 2), "auto")


def test_the_profiles_accept_auto_and_keep_the_quality_decisions():
    raw = render_profile("default")
    assert raw["sampling"]["precision"] == "auto"
    assert raw["train"]["per_problem"]["twocar"]["precision"] == "auto"
    assert raw["train"]["precision"] == "fp32"  # the tabletop's bf16 failed its val rule: not a speed choice
    smoke = render_profile("smoke")
    assert smoke["sampling"]["precision"] == "auto" and smoke["train"]["per_problem"]["twocar"]["precision"] == "auto"


def test_models_at_once_never_oversubscribe_the_cores():
    assert train_workers(2, 1, cores=2) == 2
    assert train_workers(2, 1, cores=1) == 1
    assert train_workers(4, 2, cores=4) == 2
    assert train_workers(3, 1, cores=64) == 3
    assert train_workers(2, 4, cores=2) == 1


def test_auto_train_workers_follow_the_cores_and_the_jobs():
    assert train_workers("auto", 1, cores=2, jobs=6) == 2  # the default profile on 2 cores
    assert train_workers("auto", 1, cores=8, jobs=6) == 6  # every model at once on 8
    assert train_workers("auto", 2, cores=8, jobs=6) == 4
    assert train_workers("auto", 4, cores=2, jobs=6) == 1
    assert train_workers(4, 1, cores=8, jobs=2) == 2  # never more than there are models


def test_the_estimate_on_more_cores_trains_more_models_at_once(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    raw = render_profile("smoke")
    raw["problems"], raw["variants"], raw["seeds"] = ["tabletop"], ["vanilla", "constrained"], [0, 1, 2]
    raw["runtime"].update(train_workers="auto", model_threads=1)
    (tmp_path / "params.yaml").write_text(json.dumps(raw))
    params = load_params(tmp_path / "params.yaml")
    cal = Calibration(solve_s=0.1, train_step_s={"vanilla": 0.01, "constrained": 0.03}, kept_per_start=0.64)
    two, eight = (
        stage_estimates(params, {"tabletop": cal}, 2.0, ["train@tabletop"], dvc_s=3.0, cores=n)["train@tabletop"]
        for n in (2, 8)
    )
    fixed = 3.0 + 1.5 * 2.0 + 2.0 + 6 * 2.0  # start-up, the workers' start-up, each model's MLflow run
    assert (two - fixed) / (eight - fixed) == pytest.approx(3.0)  # 2 models at once against all 6


def test_machine_tags_name_the_cpu_and_its_isa():
    tags = machine_tags()
    assert set(tags) >= {"machine.cpu", "machine.isa", "machine.cores", "machine.torch", "machine.onednn"}
    assert all(isinstance(v, str) and v for v in tags.values())
    assert tags["machine.isa"] == isa_level() and tags["machine.torch"] == torch.__version__
    assert cpu_info()["native_bf16"] == (cpu_info()["amx"] or cpu_info()["avx512_bf16"])


def test_stage_estimates_by_hand(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    raw = render_profile("smoke")
    raw["problems"], raw["variants"], raw["seeds"] = ["tabletop"], ["vanilla", "constrained"], [0, 1]
    raw["runtime"].update(threads=2, train_workers=2)
    raw["solver"]["workers"] = 2
    raw["generate"]["tabletop"].update(n_train=10, n_val=6, n_test=6, starts=3, test_starts=2)
    raw["train"].update(epochs=5, batch_size=4)
    (tmp_path / "params.yaml").write_text(json.dumps(raw))
    params = load_params(tmp_path / "params.yaml")
    kept = get_problem("tabletop").kept_per_start  # the problem's prior of kept solutions per start: 0.64
    cal = Calibration(solve_s=0.1, train_step_s={"vanilla": 0.01, "constrained": 0.03}, kept_per_start=kept)
    monkeypatch.setattr("trajdiff.estimate.cpu_info", lambda: {"cores": 2})
    stages = ["generate@tabletop", "train@tabletop", "report"]
    est = stage_estimates(params, {"tabletop": cal}, 2.0, stages, dvc_s=3.0)
    fixed = 3.0 + 1.5 * 2.0  # DVC's per-stage cost + STAGE_START_FACTOR x the start-up
    # generate: a worker pool's start-up, then ((10 + 6) * 3 + 6 * 2) solves * 0.1 s / 2 workers
    assert est["generate@tabletop"] == pytest.approx(fixed + 2.0 + 60 * 0.1 / 2)
    # train: 5 epochs * floor(10 * 3 * 0.64 / 4) = 4 batches; (0.01 + 0.03) s per seed pair, 2 seeds, 2 at once, +10 %;
    # the two workers' start-up; 2 s of MLflow logging per model (4 models)
    assert kept == 0.64
    assert est["train@tabletop"] == pytest.approx(fixed + 1.1 * 5 * 4 * 0.04 * 2 / 2 + 2.0 + 4 * 2.0)
    assert est["report"] == pytest.approx(fixed + 2 * 2.0)


def test_time_to_solution_estimate_by_hand(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    raw = render_profile("smoke")
    raw["problems"], raw["variants"], raw["seeds"] = ["tabletop"], ["vanilla", "constrained"], [0, 1]
    raw["solver"]["workers"] = 2
    raw["projection"].update(steps=10, per_problem={})
    raw["sampling"]["guidance"]["tabletop"] = 0.0  # no CFG: one denoiser pass a step
    raw["time_to_solution"]["tabletop"] = {
        "n_problems": 5, "k": 3, "order_seed": 0, "sampler": "ddim", "steps": 2,
        "arms": ["constrained", "constrained_proj", "uniform", "nearest"],
        "rank": {"nearest": {"draw": 8, "solve": 1, "penalty": 1.0}},
    }  # fmt: skip
    (tmp_path / "params.yaml").write_text(json.dumps(raw))
    params = load_params(tmp_path / "params.yaml")
    cal = Calibration(solve_s=0.1, forward_call_s=0.002, forward_per_row_s=0.001, instance_step_s=0.003)
    est = stage_estimates(params, {"tabletop": cal}, 2.0, ["time_to_solution@tabletop"], dvc_s=3.0)
    warm = 0.35 * 0.1  # WARM_SOLVE_FRACTION x a solve from a uniform guess
    sample = 2 * (0.002 + 3 * 0.001)  # 2 DDIM steps of a batch of k = 3
    constrained = 2 * (2 * warm + sample)  # per model seed (2): ceil(3 / 2) = 2 rounds of solves, the sampling
    projected = 2 * (2 * warm + sample + 10 * 0.003)  # and 10 steps of the per-instance projection
    uniform, nearest = 2 * 0.1, 1 * warm  # one run each; nearest ranks 8 neighbours and solves the best 1
    per_instance = constrained + projected + uniform + nearest
    assert est["time_to_solution@tabletop"] == pytest.approx(3.0 + 1.5 * 2.0 + 2.0 + 5 * per_instance)
    raw["sampling"]["guidance"]["tabletop"] = 4.0  # CFG doubles the passes of the two trained runs' sampling
    (tmp_path / "params.yaml").write_text(json.dumps(raw))
    cfg = stage_estimates(load_params(tmp_path / "params.yaml"), {"tabletop": cal}, 2.0, ["time_to_solution@tabletop"])
    assert cfg["time_to_solution@tabletop"] - est["time_to_solution@tabletop"] == pytest.approx(5 * 2 * 2 * sample)


@pytest.mark.slow
def test_the_printed_estimate_is_within_2x_of_the_real_smoke_run(project):
    """`python -m trajdiff.estimate` (what `make run` prints first) against the same project's `dvc repro`."""
    est, real = project["estimate"], project["repro_s"]
    total = sum(est["stages"].values())
    assert set(est["stages"]) >= {"generate@tabletop", "train@tabletop", "report"}
    assert 0.5 <= total / real <= 2.0, f"estimated {total:.0f} s, the run took {real:.0f} s"
    assert "machine:" in project["estimate_log"] and "precision tabletop" in project["estimate_log"]
    if not cpu_info()["native_bf16"]:  # the smoke profile never runs emulated bf16
        assert est["precision"]["tabletop"] == {"train": "fp32", "sample": "fp32"}
