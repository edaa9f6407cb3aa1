"""The train step: models trained two at once equal those trained alone; a finished model is reused, bit for bit."""

import logging
import shutil

import pytest
import torch
import yaml

from trajdiff.dataset.generate import normalisation_from
from trajdiff.infra.config import load_params, render_profile
from trajdiff.infra.io import write_json
from trajdiff.modeling.training import TrainJob, train_models
from trajdiff.problems import get_problem


def _workspace(root, small_data):
    """A project directory with the tabletop data and the smoke profile's params (one arm, two seeds)."""
    root.mkdir()
    data = root / "data" / "tabletop"
    shutil.copytree(small_data["tabletop"], data)
    norm = normalisation_from(get_problem("tabletop"), data, kind="box")  # what the generate stage writes
    write_json(norm.to_dict(), data / "normalisation.json")
    raw = render_profile("smoke")
    raw.update(problems=["tabletop"], variants=["vanilla"], seeds=[0, 1])
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return root


def _train(root, workers, monkeypatch) -> dict:
    monkeypatch.chdir(root)
    params = load_params("params.yaml")
    jobs = [TrainJob("tabletop", "vanilla", s, 1) for s in (0, 1)]
    done = {}
    train_models(params, jobs, workers=workers, on_done=lambda job, res: done.setdefault(job.name, res))
    weights = {j.name: torch.load(j.paths()["model"], weights_only=True)["model"] for j in jobs}
    return {"done": done, "weights": weights}


def test_models_trained_two_at_once_equal_those_trained_alone(small_data, tmp_path, monkeypatch):
    pool = _train(_workspace(tmp_path / "pool", small_data), 2, monkeypatch)
    alone = _train(_workspace(tmp_path / "alone", small_data), 1, monkeypatch)
    assert set(pool["done"]) == set(alone["done"]) == {"vanilla-0", "vanilla-1"}
    for name in ("vanilla-0", "vanilla-1"):
        a, b = pool["weights"][name], alone["weights"][name]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    w0, w1 = pool["weights"]["vanilla-0"], pool["weights"]["vanilla-1"]
    assert not all(torch.equal(w0[k], w1[k]) for k in w0)  # two seeds, two models
    assert pool["done"]["vanilla-0"]["metrics"]["threads"] == 1


def test_a_finished_model_is_written_again_from_its_checkpoint_without_training(
    small_data, tmp_path, monkeypatch, caplog
):
    root = _workspace(tmp_path / "ws", small_data)
    first = _train(root, 1, monkeypatch)
    model = root / "models/tabletop/vanilla-0.pt"
    before = model.read_bytes()
    model.unlink()  # what DVC does to a stage's outputs before it reruns the stage
    with caplog.at_level(logging.INFO, logger="trajdiff.modeling.training"):
        again = _train(root, 1, monkeypatch)
    assert "tabletop/vanilla-0: its finished checkpoint matches params, data and code: reused" in caplog.text
    after = model.read_bytes()
    assert after == before
    assert again["done"]["vanilla-0"]["metrics"]["steps"] == first["done"]["vanilla-0"]["metrics"]["steps"]


def test_a_failing_model_does_not_stop_the_others(small_data, tmp_path, monkeypatch):
    root = _workspace(tmp_path / "ws", small_data)
    monkeypatch.chdir(root)
    params = load_params("params.yaml")
    done = []
    # a bad input is raised as itself (the stage prints its message, no traceback) once the other models are written
    jobs = [TrainJob("tabletop", "vanilla", 0, 1), TrainJob("nosuchproblem", "vanilla", 1, 1)]
    with pytest.raises(SystemExit, match="problem 'nosuchproblem' is not in params.problems"):
        train_models(params, jobs, workers=2, on_done=lambda job, res: done.append(job.name))
    assert done == ["vanilla-0"] and (root / "models/tabletop/vanilla-0.pt").exists()
    # anything else is a RuntimeError naming the model, with the worker's exception as its cause
    jobs = [TrainJob("tabletop", "vanilla", 1, 1), TrainJob("tabletop", "vanilla", 2, 0)]  # 0 threads: torch refuses
    with pytest.raises(RuntimeError, match="1 of 2 models failed; first: tabletop/vanilla-2"):
        train_models(params, jobs, workers=2, on_done=lambda job, res: done.append(job.name))
    assert done == ["vanilla-0", "vanilla-1"]


def test_the_model_file_holds_what_sampling_needs_and_loads_into_the_network_it_was_trained_as(
    small_data, tmp_path, monkeypatch
):
    """No optimizer state (it stays in the checkpoint); load_trained (meta device + assign) = the plain load."""
    from trajdiff.infra.config import ModelParams
    from trajdiff.infra.io import write_torch
    from trajdiff.modeling.models import IncompatibleModelError, build_model, load_trained

    root = _workspace(tmp_path / "ws", small_data)
    _train(root, 1, monkeypatch)
    path = root / "models/tabletop/vanilla-0.pt"
    state = torch.load(path, weights_only=True)
    assert set(state) == {"config", "normaliser", "model", "ema", "history", "val_history"}
    assert "optimizer" in torch.load(root / "checkpoints/tabletop/vanilla-0.pt", weights_only=True)
    problem = get_problem("tabletop")
    model, *_ = load_trained(path, problem, use_ema=True)
    plain = build_model(problem, ModelParams(**state["config"]["model"]))
    plain.load_state_dict(state["ema"])
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(5, problem.x_dim, generator=g), torch.rand(5, problem.cond_dim, generator=g)
    t = torch.tensor([0, 3, 7, 11, 19])
    with torch.no_grad():
        assert torch.equal(model(x, t, y), plain.eval()(x, t, y))
    assert all(p.requires_grad and not p.is_meta for p in model.parameters())
    state["ema"].pop(next(iter(state["ema"])))  # a file whose weights lack a tensor: refused, naming the file
    write_torch(state, tmp_path / "bad.pt")
    with pytest.raises(IncompatibleModelError, match=r"bad.pt: its weights do not fit .*Missing key"):
        load_trained(tmp_path / "bad.pt", problem, use_ema=True)


def test_a_constrained_model_writes_its_diagnostics_and_the_same_weights_without_them(
    small_data, tmp_path, monkeypatch
):
    """metrics/train/P/V-S_diag.csv and plots/train/P/V-S_diag.png; DIAG_EVERY 0 (off) trains the same weights."""
    import numpy as np
    import pandas as pd

    from trajdiff.diffusion.diagnostics import diag_columns
    from trajdiff.modeling import training

    out = {}
    for every in (2, 0):
        root = _workspace(tmp_path / f"every{every}", small_data)
        raw = yaml.safe_load((root / "params.yaml").read_text())
        raw.update(variants=["constrained"], seeds=[0])
        raw["train"]["epochs"] = 6  # 18 rows, batch 32: one step per epoch
        (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
        (root / "gt/tabletop").mkdir(parents=True)  # the train stage reads mu_GT's curve for any term
        K = raw["model"]["diffusion_steps"]
        pd.DataFrame({"t": np.arange(K), "mean": np.linspace(0.1, 5.0, K)}).to_parquet(
            root / "gt/tabletop/curve.parquet"
        )
        monkeypatch.chdir(root)
        monkeypatch.setattr(training, "DIAG_EVERY", every)
        job, done = TrainJob("tabletop", "constrained", 0, 1), {}
        train_models(load_params("params.yaml"), [job], workers=1, on_done=lambda j, res, done=done: done.update(res))
        out[every] = (done, torch.load(job.paths()["model"], weights_only=True)["model"], root)
    done, weights, root = out[2]
    assert [r["step"] for r in done["diag_history"]] == [2, 4, 6] and done["constrained"]
    lines = (root / "metrics/train/tabletop/constrained-0_diag.csv").read_text().splitlines()
    assert lines[0] == ",".join(diag_columns()) and [ln.split(",")[0] for ln in lines[1:]] == ["2", "4", "6"]
    assert (root / "plots/train/tabletop/constrained-0_diag.png").read_bytes()[:4] == b"\x89PNG"
    # the validation curve (val_every 1: six rows), the numbers of the model file's val_history to 6 digits
    val = pd.read_csv(root / "metrics/train/tabletop/constrained-0_val.csv")
    history = torch.load(root / "models/tabletop/constrained-0.pt", weights_only=True)["val_history"]
    assert tuple(val.columns) == training.VAL_COLUMNS and list(val.epoch) == [1, 2, 3, 4, 5, 6]
    assert val.ema_l_diff.tolist() == pytest.approx([h["ema"]["l_diff"] for h in history], rel=1e-5)
    assert val.raw_l_vio.tolist() == pytest.approx([h["raw"]["l_vio"] for h in history], rel=1e-5)
    assert (val.raw_l_vio > 0).all()  # a constrained model: its term is in the validation loss
    off_done, off_weights, off_root = out[0]
    assert off_done["diag_history"] == [] and all(torch.equal(weights[k], off_weights[k]) for k in weights)
    assert (off_root / "metrics/train/tabletop/constrained-0_diag.csv").read_text().count("\n") == 1  # header only


def test_the_arm_with_both_terms_trains_and_samples_through_the_stage_path(small_data, tmp_path, monkeypatch):
    """constrained_both (default variants; the smoke profile leaves it out): train_models logs its x0 term beside the
    paper's, and its model file loads and samples finite candidates."""
    import numpy as np
    import pandas as pd

    from trajdiff.modeling.models import load_trained
    from trajdiff.modeling.sampler import model_samples

    root = _workspace(tmp_path / "both", small_data)
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw.update(variants=["vanilla", "constrained", "constrained_both"], seeds=[0])
    raw["train"].update(epochs=4, log_every=1)  # one step per epoch, each one logged
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    (root / "gt/tabletop").mkdir(parents=True)
    K = raw["model"]["diffusion_steps"]
    pd.DataFrame({"t": np.arange(K), "mean": np.linspace(0.1, 5.0, K)}).to_parquet(root / "gt/tabletop/curve.parquet")
    monkeypatch.chdir(root)
    params, job, done = load_params("params.yaml"), TrainJob("tabletop", "constrained_both", 0, 1), {}
    train_models(params, [job], workers=1, on_done=lambda j, res: done.update(res))
    curve = pd.read_csv(root / "metrics/train/tabletop/constrained_both-0.csv")
    assert (curve.l_vio > 0).any() and (curve.x0_ratio_mean > 0).any()  # both terms in its loss
    problem = get_problem("tabletop")
    model, schedule, norm, _ = load_trained(job.paths()["model"], problem, use_ema=True)
    _, p = problem.sample_instances(2, 0)
    x, _ = model_samples(problem, model, schedule, norm, p, n_samples=2, prediction=params.model.prediction,
                         cfg=params.sampling, generator=torch.Generator().manual_seed(0), progress=False)  # fmt: skip
    assert x.shape == (4, problem.x_dim) and np.isfinite(x).all()
