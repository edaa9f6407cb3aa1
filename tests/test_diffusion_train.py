"""Trainer: learning, determinism, bit-identical resume, NaN guard, checkpoint contents."""

import os

import pytest
import torch
from conftest import fit

from trajdiff.diffusion.checkpoint import load_checkpoint
from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.trainer import validation_losses

D, DY, K = 9, 3, 50


def dataset(n, seed):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(n, DY, generator=g)
    A = torch.linspace(-2, 2, DY * D).view(DY, D)
    return torch.tanh(y @ A + 0.05 * torch.randn(n, D, generator=g)), y


XT, YT = dataset(64, 0)
XV, YV = dataset(32, 1)


def model():
    torch.manual_seed(0)
    return ResMLP(dim=D, cond_dim=DY, width=32, n_blocks=2, cond_hidden=(16, 32))


def vio(x, y):  # cheap differentiable "violation": distance of the first coordinate from 0.5 beyond 0.1
    return torch.relu((x[:, 0] - 0.5) ** 2 - 0.01)


MU = torch.linspace(0.01, 1.0, K)
BASE = dict(x_train=XT, y_train=YT, x_val=XV, y_val=YV, batch_size=16, lr=1e-3, seed=0)


def run(m=None, **kw):
    kw = {**BASE, **kw}
    if kw["x_val"] is None:
        kw["y_val"] = None
    return fit(m or model(), DDPMSchedule(n_steps=K), **kw)


def params_equal(a, b):
    return all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def test_training_lowers_validation_loss():
    m = model()
    before = validation_losses(m, HybridLoss(DDPMSchedule(n_steps=K), prediction="v"), XV, YV, batch_size=16)["l_diff"]
    logs = []
    out = run(m, epochs=75, loss_kwargs=dict(prediction="v"), log_every=50, on_log=lambda s, d: logs.append((s, d)))
    assert out["steps"] == 300 and out["completed"] and len(out["val_history"]) == 75
    assert [s for s, _ in logs] == list(range(50, 301, 50))
    assert set(logs[0][1]) >= {"loss", "l_diff", "l_vio", "ratio_mean", "floor_frac"}
    assert out["val"]["raw"]["l_diff"] < 0.6 * before
    assert out["val"]["ema"]["l_diff"] < before
    assert logs[-1][1]["l_diff"] < logs[0][1]["l_diff"]


def test_same_seed_same_weights_and_constrained_run():
    kw = dict(epochs=5, violation_fn=vio, mu_curve=MU, loss_kwargs=dict(prediction="v", lam=0.1), log_every=10)
    a, b = model(), model()
    ra, rb = run(a, **kw), run(b, **kw)
    assert params_equal(a, b) and ra["history"] == rb["history"]
    assert ra["val"]["raw"]["l_vio"] > 0 and ra["history"][-1]["ratio_mean"] > 0
    c = model()
    run(c, **{**kw, "seed": 1})
    assert not params_equal(a, c)


def test_resume_is_bit_identical(tmp_path):
    kw = dict(
        epochs=4,
        violation_fn=vio,
        mu_curve=MU,
        loss_kwargs=dict(mu_mode="per_sample", mu_draws=3),
        log_every=5,
        extra_state={"norm": {"lo": [0.0], "hi": [1.0]}},
    )
    ref = model()
    r_ref = run(ref, **kw)

    path = str(tmp_path / "ckpt.pt")
    first = model()
    r1 = run(first, checkpoint_path=path, max_steps=6, **kw)  # stops mid-epoch 1 (4 batches per epoch)
    assert not r1["completed"] and r1["steps"] == 6 and os.path.exists(path)
    ck = load_checkpoint(path)
    assert ck["state"]["step"] == 6 and ck["state"]["batch"] == 2 and ck["extra_state"] == kw["extra_state"]

    second = model()  # fresh weights: everything must come from the checkpoint
    r2 = run(second, checkpoint_path=path, **kw)
    assert r2["completed"] and r2["steps"] == r_ref["steps"] == 16
    assert params_equal(second, ref)
    ema2, ema_ref = r2["trainer"].ema.shadow, r_ref["trainer"].ema.shadow
    assert all(torch.equal(ema2[k], ema_ref[k]) for k in ema_ref)
    assert r2["history"] == r_ref["history"] and r2["val"] == r_ref["val"]
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_resume_after_crash_in_callback(tmp_path):
    kw = dict(epochs=3, loss_kwargs=dict(prediction="eps"), log_every=3)
    ref = model()
    run(ref, **kw)
    path = str(tmp_path / "ckpt.pt")

    def crash(step, logs):
        if step == 9:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(model(), checkpoint_path=path, checkpoint_every_steps=4, on_log=crash, **kw)
    assert load_checkpoint(path)["state"]["step"] == 8
    resumed = model()
    run(resumed, checkpoint_path=path, **kw)
    assert params_equal(resumed, ref)


def test_nan_raises_and_writes_no_checkpoint(tmp_path):
    path = str(tmp_path / "ckpt.pt")
    nan_vio = lambda x, y: vio(x, y) * float("nan")
    with pytest.raises(FloatingPointError, match="step 1"):
        run(epochs=2, violation_fn=nan_vio, mu_curve=MU, checkpoint_path=path)
    assert os.listdir(tmp_path) == []

    calls = {"n": 0}

    def late_nan(x, y):
        calls["n"] += 1
        return vio(x, y) * (float("nan") if calls["n"] > 5 else 1.0)

    with pytest.raises(FloatingPointError, match="step 6"):
        run(epochs=2, violation_fn=late_nan, mu_curve=MU, checkpoint_path=path, checkpoint_every_steps=2, x_val=None)
    assert load_checkpoint(path)["state"]["step"] == 4  # the last good checkpoint, not the broken step
    assert os.listdir(tmp_path) == ["ckpt.pt"]
