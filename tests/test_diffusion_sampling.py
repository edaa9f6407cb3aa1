"""Sampling: golden numbers, hand-written loops, and an oracle denoiser."""

import pytest
import torch

from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.sampling import guided_output, sample
from trajdiff.diffusion.schedule import DDPMSchedule

Y = torch.tensor([[0.1, 0.5, 0.9], [0.8, 0.2, 0.4]])


@pytest.fixture(scope="module")
def sch():
    return DDPMSchedule(n_steps=500)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ResMLP(dim=9, cond_dim=3, width=16, n_blocks=2, cond_hidden=(8, 16)).eval()


# computed once with torch 2.13 CPU (same with 1 or 2 threads)
GOLDEN = {
    "ddpm": (
        dict(),
        [
            -0.972578,
            0.8301491,
            1.0,
            0.5801286,
            0.9477614,
            1.0,
            -0.5572397,
            -0.8689142,
            0.4640696,
            0.4834103,
            1.0,
            -1.0,
            0.9045705,
            0.9231696,
            -0.8954809,
            -1.0,
            0.9796201,
            0.2883176,
        ],
    ),
    "v_posterior_rescale": (
        dict(prediction="v", rescale=0.7, variance="posterior"),
        [
            -0.9871751,
            0.5574836,
            1.0,
            -0.117179,
            0.8502611,
            0.8817802,
            -0.0062537,
            -0.7847939,
            0.6128142,
            0.5946389,
            1.0,
            -1.0,
            0.8948542,
            0.932604,
            -0.6288289,
            -1.0,
            0.8892615,
            0.143004,
        ],
    ),
}


@pytest.mark.parametrize("name", list(GOLDEN))
def test_golden_sampling_loop(sch, tiny, name):
    kw, want = GOLDEN[name]
    x = sample(tiny, sch, Y, generator=torch.Generator().manual_seed(0), x_dim=9, **kw)
    assert x.shape == (2, 9) and x.abs().max() <= 1.0
    assert torch.allclose(x.flatten(), torch.tensor(want), atol=1e-5)


def _hand_loop(model, sch, y, seed, w):
    """Ancestral DDPM written out: two separate (unbatched) passes, guided eps, clipped x0, posterior mean, beta
    noise."""
    g = torch.Generator().manual_seed(seed)
    B = len(y)
    x = torch.randn(B, 9, generator=g)
    keep, drop = torch.zeros(B, dtype=torch.bool), torch.ones(B, dtype=torch.bool)
    betas = sch.betas.double()  # coefficients in float64: 1 - abar in float32 is too coarse near t = 0
    abars = torch.cumprod(1 - betas, 0)
    with torch.no_grad():
        for k in reversed(range(sch.n_steps)):
            t = torch.full((B,), k)
            eps = model(x, t, y, keep)
            if w:
                eps = (w + 1) * eps - w * model(x, t, y, drop)
            ab, beta = abars[k], betas[k]
            abp = abars[k - 1] if k > 0 else torch.tensor(1.0, dtype=torch.float64)
            x0 = ((x - (1 - ab).sqrt().float() * eps) / ab.sqrt().float()).clamp(-1, 1)
            x = (beta * abp.sqrt() / (1 - ab)).float() * x0 + ((1 - abp) * (1 - beta).sqrt() / (1 - ab)).float() * x
            if k > 0:
                x = x + beta.sqrt().float() * torch.randn(B, 9, generator=g)
    return x.clamp(-1, 1)


@pytest.mark.parametrize("w", [0.0, 4.0])
def test_matches_hand_loop(sch, tiny, w):
    got = sample(tiny, sch, Y, generator=torch.Generator().manual_seed(7), x_dim=9, guidance=w)
    assert torch.allclose(got, _hand_loop(tiny, sch, Y, 7, w), atol=1e-5)


def test_guided_output_single_batched_pass():
    calls = []

    class Probe(torch.nn.Module):
        def forward(self, x, t, y, drop):
            calls.append(len(x))
            return x + 10.0 * (~drop).float()[:, None]  # cond: x + 10, null: x

    x, t = torch.zeros(2, 9), torch.zeros(2, dtype=torch.long)
    out = guided_output(Probe(), x, t, Y, guidance=4.0)
    assert calls == [4] and torch.allclose(out, torch.full((2, 9), 50.0))  # (4 + 1) * 10 - 4 * 0
    assert torch.allclose(guided_output(Probe(), x, t, Y, guidance=0.0), torch.full((2, 9), 10.0)) and calls[-1] == 2


class Oracle(torch.nn.Module):
    """Exact denoiser of the Dirac data distribution at x_star: eps = (x - sqrt(abar) x*) / sqrt(1 - abar) (or v)."""

    def __init__(self, sch, x_star, prediction):
        super().__init__()
        self.sch, self.x_star, self.prediction = sch, x_star, prediction

    def forward(self, x, t, y, drop):
        a, s = self.sch.sqrt_alpha_bars[t][:, None], self.sch.sqrt_one_minus_alpha_bars[t][:, None]
        eps = (x - a * self.x_star) / s
        return eps if self.prediction == "eps" else a * eps - s * self.x_star


@pytest.mark.parametrize("prediction", ["eps", "v"])
@pytest.mark.parametrize(
    "kw",
    [
        dict(sampler="ddpm"),
        dict(sampler="ddpm", clip_x0=False, variance="posterior"),
        dict(sampler="ddim", ddim_steps=20),
        dict(sampler="ddim", ddim_steps=7, clip_x0=False),
    ],
)
def test_oracle_recovers_data_point(prediction, kw):
    sch = DDPMSchedule(n_steps=100)
    x_star = torch.linspace(-0.9, 0.9, 9)
    x = sample(
        Oracle(sch, x_star, prediction),
        sch,
        Y,
        generator=torch.Generator().manual_seed(1),
        x_dim=9,
        prediction=prediction,
        guidance=4.0,
        rescale=0.7,
        **kw,
    )
    assert torch.allclose(x, x_star.expand(2, 9), atol=1e-4)


def test_ddim_deterministic_and_progress(sch, tiny):
    ticks = []
    a = sample(
        tiny,
        sch,
        Y,
        generator=torch.Generator().manual_seed(3),
        x_dim=9,
        sampler="ddim",
        ddim_steps=10,
        progress=lambda i, n: ticks.append((i, n)),
    )
    b = sample(tiny, sch, Y, generator=torch.Generator().manual_seed(3), x_dim=9, sampler="ddim", ddim_steps=10)
    assert torch.equal(a, b) and ticks[0] == (0, 10) and len(ticks) == 10
    with pytest.raises(ValueError):
        sample(tiny, sch, Y, generator=torch.Generator(), x_dim=9, sampler="euler")
    K = sch.n_steps  # more DDIM steps than the schedule has would repeat steps (and cost K-fold)
    with pytest.raises(ValueError, match=f"ddim_steps={K + 1} must be between 1 and the model's {K} diffusion steps"):
        sample(tiny, sch, Y, generator=torch.Generator(), x_dim=9, sampler="ddim", ddim_steps=K + 1)


def test_options_group_is_the_old_keywords(sch, tiny):
    """SampleOptions and its fields as keywords draw the same chain; keywords override options; typos are errors."""
    from trajdiff.diffusion.sampling import SampleOptions

    kw = dict(prediction="v", guidance=2.0, sampler="ddim", ddim_steps=7, clip_x0=False)
    by_keywords = sample(tiny, sch, Y, generator=torch.Generator().manual_seed(2), x_dim=9, **kw)
    by_options = sample(tiny, sch, Y, generator=torch.Generator().manual_seed(2), x_dim=9, options=SampleOptions(**kw))
    mixed = sample(
        tiny, sch, Y, generator=torch.Generator().manual_seed(2), x_dim=9, options=SampleOptions(**kw), guidance=0.0
    )
    assert torch.equal(by_keywords, by_options) and not torch.equal(mixed, by_options)
    with pytest.raises(TypeError, match="unexpected keyword argument 'guidence'"):
        sample(tiny, sch, Y, generator=torch.Generator(), x_dim=9, guidence=1.0)
