"""Mixed precision (bf16 autocast on the CPU) and the learning-rate schedule of the Trainer."""

import math

import pytest
import torch
from conftest import fit, train_params

from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.losses import hybrid_loss
from trajdiff.diffusion.precision import AutocastModel, check_precision
from trajdiff.diffusion.sampling import sample
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.trainer import lr_at
from trajdiff.infra.config import TrainParams

D, DY, K = 9, 3, 50


def model():
    torch.manual_seed(0)
    return ResMLP(dim=D, cond_dim=DY, width=64, n_blocks=2, cond_hidden=(16, 32))


def data(n=64):
    g = torch.Generator().manual_seed(0)
    y = torch.rand(n, DY, generator=g)
    return torch.tanh(y @ torch.linspace(-2, 2, DY * D).view(DY, D)), y


def test_bf16_loss_is_close_to_fp32_and_outputs_are_fp32():
    m, sched, (x, y) = model(), DDPMSchedule(n_steps=K), data()
    losses = {}
    for prec in ("fp32", "bf16"):
        net = AutocastModel(m, prec)
        out = net(x, torch.zeros(len(x), dtype=torch.long), y, torch.zeros(len(x), dtype=torch.bool))
        assert out.dtype == torch.float32
        losses[prec] = hybrid_loss(
            net,
            sched,
            x,
            y,
            generator=torch.Generator().manual_seed(3),
            prediction="v",
            violation_fn=lambda a, b: (a**2).sum(1),
            mu_curve=torch.ones(K),
        )["loss"].item()
    # bf16 keeps 8 mantissa bits: a relative error of a few 1e-3 on a mean of squares
    assert losses["bf16"] == pytest.approx(losses["fp32"], rel=2e-2)
    assert losses["bf16"] != losses["fp32"]  # autocast really ran in low precision


def test_bf16_training_learns_and_keeps_fp32_weights():
    (x, y), sched = data(), DDPMSchedule(n_steps=K)
    res = {}
    for prec in ("fp32", "bf16"):
        m = model()
        r = fit(
            m, sched, x_train=x, y_train=y, x_val=x, y_val=y, epochs=40, batch_size=16, lr=1e-3, seed=0, precision=prec
        )
        assert all(p.dtype == torch.float32 for p in m.parameters())
        res[prec] = r["val"]["raw"]["l_diff"]
    assert math.isfinite(res["bf16"]) and res["bf16"] < 0.5  # learned (an untrained v-loss is about 1)
    assert res["bf16"] == pytest.approx(res["fp32"], rel=0.15)


def test_bf16_sampling_is_close_to_fp32():
    m, sched = model(), DDPMSchedule(n_steps=K)
    m.eval()
    y = torch.rand(32, DY, generator=torch.Generator().manual_seed(1))
    xs = {
        p: sample(m, sched, y, generator=torch.Generator().manual_seed(0), x_dim=D, prediction="v", precision=p)
        for p in ("fp32", "bf16")
    }
    assert xs["bf16"].dtype == torch.float32
    err = (xs["bf16"] - xs["fp32"]).abs().mean().item()
    assert 0 < err < 0.05


def test_fp16_off_cuda_and_unknown_precision_raise_clear_errors():
    with pytest.raises(ValueError, match="needs a CUDA device.*bf16"):
        check_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="unknown precision 'fp8'"):
        AutocastModel(model(), "fp8")
    with pytest.raises(ValueError, match="needs a CUDA device"):
        fit(
            model(),
            DDPMSchedule(n_steps=K),
            x_train=data()[0],
            y_train=data()[1],
            epochs=1,
            batch_size=16,
            seed=0,
            precision="fp16",
        )


def test_lr_schedule_by_hand():
    # warm-up 10 steps to 1e-3, then cosine over the remaining 90 down to 0.1 * lr
    kw = dict(lr=1e-3, schedule="cosine", warmup_steps=10, lr_min_ratio=0.1)
    assert lr_at(0, 100, **kw) == pytest.approx(1e-4)
    assert lr_at(9, 100, **kw) == pytest.approx(1e-3)
    assert lr_at(10, 100, **kw) == pytest.approx(1e-3)
    assert lr_at(55, 100, **kw) == pytest.approx(1e-4 + 0.9e-3 * 0.5)  # half-way: cos = 0
    assert lr_at(100, 100, **kw) == pytest.approx(1e-4)
    assert lr_at(37, 100, lr=2e-3) == 2e-3  # constant
    with pytest.raises(ValueError, match="'constant' or 'cosine'"):
        lr_at(50, 100, lr=1e-3, schedule="linear")


def test_cosine_schedule_is_applied_to_the_optimizer():
    (x, y), m = data(), model()
    r = fit(
        m,
        DDPMSchedule(n_steps=K),
        x_train=x,
        y_train=y,
        epochs=3,
        batch_size=16,
        lr=1e-3,
        lr_schedule="cosine",
        seed=0,
        log_every=1,
    )
    assert r["steps"] == 12
    # the last step ran at lr_at(11, 12): the EMA-free check is the optimizer's recorded lr
    assert r["optimizer_lr"] == pytest.approx(lr_at(11, 12, lr=1e-3, schedule="cosine"))


def test_config_rejects_unknown_precision_and_schedule():
    base = train_params(precision="bf16", lr_schedule="cosine").model_dump()
    TrainParams(**base)
    with pytest.raises(ValueError, match="precision"):
        TrainParams(**{**base, "precision": "fp8"})
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainParams(**{**base, "lr_schedule": "step"})
