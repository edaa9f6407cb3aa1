"""Violation guidance of the reverse process: hand-computed moves, bit-identity when off, an exact oracle loop."""

import numpy as np
import pytest
import torch

from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.guidance import ViolationGuidance
from trajdiff.diffusion.sampling import sample
from trajdiff.diffusion.schedule import DDPMSchedule

Y = torch.tensor([[0.1, 0.5, 0.9], [0.8, 0.2, 0.4]])


def above_half(z, y):
    """V(z) = sum_i relu(z_i - 0.5): components above 0.5 violate; its gradient is 1 there, 0 elsewhere."""
    return torch.relu(z - 0.5).sum(dim=1)


class Oracle(torch.nn.Module):
    """Exact eps of the Dirac data distribution at x_star: its clean estimate is x_star from any x_t."""

    def __init__(self, sch, x_star):
        super().__init__()
        self.sch, self.x_star = sch, x_star

    def forward(self, x, t, y, drop):
        a, s = self.sch.sqrt_alpha_bars[t][:, None], self.sch.sqrt_one_minus_alpha_bars[t][:, None]
        return (x - a * self.x_star) / s


def test_mean_shift_by_hand():
    # row 0: 2 of 4 components violate -> g = (1, 1, 0, 0), rms = sqrt(2 / 4), direction = g * sqrt(2)
    # row 1: feasible -> no move
    x0 = torch.tensor([[0.9, 0.7, 0.1, -0.3], [0.2, 0.4, -1.0, 0.5]])
    guide = ViolationGuidance(above_half, last_steps=3, scale=2.0, max_move=1.0)
    got = guide.mean_shift(x0, torch.zeros(2, 1), torch.tensor(0.1))
    r2 = 2.0**0.5
    want = torch.tensor([[0.2 * r2, 0.2 * r2, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    assert torch.allclose(got, want, atol=1e-7)
    capped = ViolationGuidance(above_half, last_steps=3, scale=2.0, max_move=0.1).mean_shift(
        x0, torch.zeros(2, 1), torch.tensor(0.1)
    )
    assert torch.allclose(capped, torch.tensor([[0.1, 0.1, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]))
    assert guide.applies(2) and not guide.applies(3)


@pytest.mark.parametrize("kw", [dict(last_steps=0, scale=1.0), dict(last_steps=50, scale=0.0)])
def test_inactive_guidance_is_bit_identical(kw):
    torch.manual_seed(0)
    net = ResMLP(dim=9, cond_dim=3, width=16, n_blocks=2, cond_hidden=(8, 16)).eval()
    sch = DDPMSchedule(n_steps=60)
    plain = sample(net, sch, Y, generator=torch.Generator().manual_seed(5), x_dim=9, guidance=2.0)
    guided = sample(
        net,
        sch,
        Y,
        generator=torch.Generator().manual_seed(5),
        x_dim=9,
        guidance=2.0,
        guide=ViolationGuidance(above_half, **kw),
    )
    assert torch.equal(plain, guided)


def test_oracle_loop_keeps_only_the_last_move():
    """With the exact Dirac denoiser the clean estimate is x_star at every step, so every earlier move is undone by
    the model and the sample is x_star minus the move of step t = 0 alone: scale * sqrt(beta_0) * g / rms(g)."""
    sch = DDPMSchedule(n_steps=40)
    x_star = torch.tensor([0.9, 0.6, 0.0, -0.5])
    guide = ViolationGuidance(above_half, last_steps=40, scale=3.0, max_move=1.0)
    got = sample(
        Oracle(sch, x_star), sch, Y, generator=torch.Generator().manual_seed(2), x_dim=4, guidance=0.0, guide=guide
    )
    move = 3.0 * float(sch.betas[0].sqrt()) * 2.0**0.5  # rms of (1, 1, 0, 0) is 1 / sqrt(2)
    want = x_star - torch.tensor([move, move, 0.0, 0.0])
    assert torch.allclose(got, want.expand(2, 4), atol=1e-5)
    assert (above_half(got, None) < above_half(x_star[None], None)).all()


def test_guidance_lowers_a_problems_violation():
    """On the tabletop's V, through the sampler's API: an oracle whose data point is infeasible, guided in its last
    steps with a large step, ends with a lower V than unguided (the same generator, so the runs are paired); the
    one-pass pair gives both bit for bit."""
    from trajdiff.infra.config import SamplingParams
    from trajdiff.modeling.sampler import model_sample_pair, model_samples
    from trajdiff.problems import get_problem

    problem = get_problem("tabletop")
    rng = np.random.default_rng(0)
    p = np.stack([problem.sample_instance(rng) for _ in range(2)])
    norm = problem.normaliser()
    x_star = torch.as_tensor(norm.x_to_unit(problem.random_guesses(rng, 1)[0]), dtype=torch.float32).clamp(-0.9, 0.9)
    sch = DDPMSchedule(n_steps=30)
    cfg = SamplingParams(
        guidance={"tabletop": 0.0}, rescale=0.0, sampler="ddpm", ddim_steps=10, use_ema=True, batch_size=8, seed=0,
        precision="fp32",
    )  # fmt: skip
    kw = dict(n_samples=2, prediction="eps", cfg=cfg, progress=False)
    raw, _ = model_samples(problem, Oracle(sch, x_star), sch, norm, p, generator=torch.Generator().manual_seed(0), **kw)
    guided, _ = model_samples(
        problem,
        Oracle(sch, x_star),
        sch,
        norm,
        p,
        generator=torch.Generator().manual_seed(0),
        guide={"last_steps": 30, "scale": 1.0, "max_move": 0.05},
        **kw,
    )
    x_a, x_b, t_raw, t_branch = model_sample_pair(
        problem,
        Oracle(sch, x_star),
        sch,
        norm,
        p,
        generator=torch.Generator().manual_seed(0),
        guide={"last_steps": 30, "scale": 1.0, "max_move": 0.05},
        **kw,
    )
    assert np.array_equal(x_a, raw) and np.array_equal(x_b, guided) and t_raw > 0 and np.isfinite(t_branch)
    pr = torch.as_tensor(np.repeat(p, 2, 0))
    v_raw = problem.violation(torch.as_tensor(raw), pr)
    v_guided = problem.violation(torch.as_tensor(guided), pr)
    assert (v_raw > 1e-3).all() and (v_guided < v_raw).all()


def test_bad_guidance_is_refused():
    with pytest.raises(ValueError, match="max_move"):
        ViolationGuidance(above_half, last_steps=5, scale=1.0, max_move=0.0)
    with pytest.raises(ValueError, match="scale"):
        ViolationGuidance(above_half, last_steps=5, scale=float("nan"))
    net = ResMLP(dim=9, cond_dim=3, width=16, n_blocks=2, cond_hidden=(8, 16)).eval()
    with pytest.raises(ValueError, match="ddpm"):
        sample(
            net,
            DDPMSchedule(n_steps=10),
            Y,
            generator=torch.Generator(),
            x_dim=9,
            sampler="ddim",
            guide=ViolationGuidance(above_half, last_steps=5, scale=1.0),
        )


def test_branch_returns_both_chains_bit_for_bit():
    """One branched pass gives exactly the unguided and the guided samples of two separate passes."""
    torch.manual_seed(0)
    net = ResMLP(dim=9, cond_dim=3, width=16, n_blocks=2, cond_hidden=(8, 16)).eval()
    sch = DDPMSchedule(n_steps=60)
    guide = ViolationGuidance(above_half, last_steps=15, scale=2.0, max_move=0.1)
    kw = dict(x_dim=9, guidance=2.0)
    plain = sample(net, sch, Y, generator=torch.Generator().manual_seed(4), **kw)
    guided = sample(net, sch, Y, generator=torch.Generator().manual_seed(4), guide=guide, **kw)
    timings = {}
    pair = sample(net, sch, Y, generator=torch.Generator().manual_seed(4), guide=guide, branch=True, timings=timings,
                  **kw)  # fmt: skip
    assert torch.equal(pair[0], plain) and torch.equal(pair[1], guided) and not torch.equal(plain, guided)
    assert timings["branch_s"] > 0
    with pytest.raises(ValueError, match="ddpm"):
        sample(net, sch, Y, generator=torch.Generator(), sampler="ddim", branch=True, **kw)
