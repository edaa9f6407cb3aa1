"""DDPMSchedule against hand-derived closed forms."""

import math

import pytest
import torch

from trajdiff.diffusion.schedule import DDPMSchedule

K, S = 500, 0.008


def f(t, K=K):
    """Cosine schedule f(t) = cos(((t/K) + s) / (1 + s) * pi/2)^2 (Nichol & Dhariwal), by hand."""
    return math.cos(((t / K) + S) / (1 + S) * math.pi / 2) ** 2


def abar(t, K=K):
    """alpha_bar at 0-based step t: prod_{s<=t} f(s+1)/f(s) = f(t+1)/f(0) (telescoping; unclipped steps)."""
    return f(t + 1, K) / f(0, K)


@pytest.fixture(scope="module")
def sch():
    return DDPMSchedule(n_steps=K)


@pytest.mark.parametrize("t", [0, 1, 10, 100, 200, 499])
def test_alpha_bar_closed_form(sch, t):
    assert sch.alpha_bars.dtype == torch.float32 and sch.alpha_bars.shape == (K,)
    assert abs(sch.alpha_bars[t].item() - abar(t)) < 1e-5
    if t < 499:  # relative check too where the value is not ~0
        assert sch.alpha_bars[t].item() == pytest.approx(abar(t), rel=1e-5)


def test_last_beta_clipped(sch):
    # beta_499 = 1 - f(500)/f(499) = 1 (f(500) = cos(pi/2)^2 ~ 0) is clipped to 0.999
    assert sch.betas[499].item() == pytest.approx(0.999, abs=1e-7)
    assert sch.alpha_bars[499].item() == pytest.approx(abar(498) * (1 - 0.999), rel=1e-4)
    assert sch.betas[:499].max().item() < 0.999
    assert sch.alpha_bars_prev[0].item() == 1.0
    assert sch.alpha_bars_prev[10].item() == pytest.approx(abar(9), rel=1e-6)


def test_q_sample_scalar(sch):
    x0, eps, t = torch.tensor([[0.5]]), torch.tensor([[-1.2]]), torch.tensor([10])
    want = math.sqrt(abar(10)) * 0.5 + math.sqrt(1 - abar(10)) * (-1.2)
    assert sch.q_sample(x0, t, eps).item() == pytest.approx(want, abs=1e-6)


def test_targets_scalar(sch):
    x0, eps, t = torch.tensor([[0.5]]), torch.tensor([[-1.2]]), torch.tensor([200])
    a, b = math.sqrt(abar(200)), math.sqrt(1 - abar(200))
    assert sch.target(x0, eps, t, "eps").item() == pytest.approx(-1.2)
    assert sch.target(x0, eps, t, "v").item() == pytest.approx(a * -1.2 - b * 0.5, abs=1e-6)


@pytest.mark.parametrize("prediction", ["eps", "v"])
def test_prediction_round_trip(sch, prediction):
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(6, 5, generator=g) * 2 - 1, torch.randn(6, 5, generator=g)
    t = torch.tensor([0, 1, 10, 100, 250, 480])
    x_t = sch.q_sample(x0, t, eps)
    out = sch.target(x0, eps, t, prediction)  # the perfect model output
    assert torch.allclose(sch.predict_x0(x_t, t, out, prediction), x0, atol=2e-4)
    assert torch.allclose(sch.predict_eps(x_t, t, out, prediction), eps, atol=2e-4)
    assert torch.allclose(sch.eps_from_x0(x_t, t, x0), eps, atol=2e-3)


def test_posterior_mean_scalar(sch):
    t, x0h, xt = 100, 0.3, -0.7
    ab, abp = abar(t), abar(t - 1)
    beta, alpha = 1 - ab / abp, ab / abp
    want = beta * math.sqrt(abp) / (1 - ab) * x0h + (1 - abp) * math.sqrt(alpha) / (1 - ab) * xt
    got = sch.posterior_mean(torch.tensor([[x0h]]), torch.tensor([[xt]]), torch.tensor([t]))
    assert got.item() == pytest.approx(want, rel=1e-5)
    # at t = 0 the posterior mean is the clean estimate itself
    assert sch.posterior_mean(torch.tensor([[x0h]]), torch.tensor([[xt]]), torch.tensor([0])).item() == pytest.approx(
        x0h, abs=1e-6
    )


def test_reverse_step_scalar(sch):
    t, xt, e, z = 100, -0.7, 0.4, 1.5
    ab, abp = abar(t), abar(t - 1)
    beta, alpha = 1 - ab / abp, ab / abp
    mean = (xt - beta / math.sqrt(1 - ab) * e) / math.sqrt(alpha)  # paper Eq. reverse sample
    post_var = beta * (1 - abp) / (1 - ab)
    T, X, E, Z = torch.tensor([t]), torch.tensor([[xt]]), torch.tensor([[e]]), torch.tensor([[z]])
    assert sch.reverse_step(X, T, E, Z).item() == pytest.approx(mean + math.sqrt(beta) * z, rel=1e-5)
    assert sch.reverse_step(X, T, E, Z, variance="posterior").item() == pytest.approx(
        mean + math.sqrt(post_var) * z, rel=1e-5
    )
    assert sch.reverse_step(X, T, E, None).item() == pytest.approx(mean, rel=1e-5)
    # clip_x0: x0_hat = (xt - sqrt(1-ab) e) / sqrt(ab) clipped to [-1, 1], then the posterior mean
    x0h = max(-1.0, min(1.0, (xt - math.sqrt(1 - ab) * 3.0) / math.sqrt(ab)))
    assert x0h == -1.0
    want = beta * math.sqrt(abp) / (1 - ab) * x0h + (1 - abp) * math.sqrt(alpha) / (1 - ab) * xt
    got = sch.reverse_step(X, T, torch.tensor([[3.0]]), None, clip_x0=True)
    assert got.item() == pytest.approx(want, rel=1e-5)


def test_reverse_step_t0_is_clean_estimate(sch):
    X, E, Z = torch.tensor([[0.2], [0.2]]), torch.tensor([[0.1], [0.1]]), torch.tensor([[2.0], [2.0]])
    out = sch.reverse_step(X, torch.tensor([0, 1]), E, Z)
    want0 = (0.2 - math.sqrt(1 - abar(0)) * 0.1) / math.sqrt(abar(0))  # x0_hat, no noise
    assert out[0].item() == pytest.approx(want0, rel=1e-5)
    assert out[1].item() != pytest.approx(out[0].item(), abs=1e-3)  # row t = 1 did get noise


def test_errors_and_device(sch):
    x = torch.zeros(1, 1)
    with pytest.raises(ValueError):
        sch.predict_x0(x, torch.tensor([0]), x, "x0")
    with pytest.raises(ValueError):
        sch.reverse_step(x, torch.tensor([3]), x, x, variance="learned")
    assert DDPMSchedule(n_steps=20).to("cpu").betas.device.type == "cpu"
