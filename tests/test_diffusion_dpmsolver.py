"""DPM-Solver++(2M) (sampler="dpmpp2m") against diffusers' DPMSolverMultistepScheduler, and its contract."""

import pytest
import torch

from trajdiff.diffusion.sampling import sample
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.config import SamplingParams

K, D = 50, 3
NO_BOX = (torch.full((D,), -1e9), torch.full((D,), 1e9))

# diffusers 0.43.0 DPMSolverMultistepScheduler(num_train_timesteps=50, trained_betas=DDPMSchedule(n_steps=50).betas,
# solver_order=2, algorithm_type="dpmsolver++", final_sigmas_type="zero", lower_order_final=True), in float64, with
# set_timesteps(timesteps=our [49, .., t_1]), from the same x_{K-1} (torch.Generator().manual_seed(0)) and the Toy
# model below; computed once with diffusers installed (it is not a dependency of the project).
DIFFUSERS = {
    ("v", 5): [
        [0.47670305058463647, -0.5194918964322315, -1.5433476715520191],
        [-0.2221133040794179, -1.1197591072961743, -1.2903182600844036],
    ],
    ("v", 10): [
        [0.5852446576485808, -0.5374687209347533, -1.6913555421080773],
        [-0.1951673451733827, -1.2068155598159953, -1.3990363186036048],
    ],
    ("eps", 5): [  # eps from x_{49} of the cosine schedule divides by sqrt(abar) ~ 0.03: large, compared relatively
        [361.97995963640085, -391.20980592138284, -1165.3129950246882],
        [-57.92749230887915, -736.6076046854852, -865.5617265868522],
    ],
}


class Toy(torch.nn.Module):
    """out(x, t, y) = 0.3 x + 0.5 sin(y_0 + t / K): analytic, so the reference evaluates the very same function."""

    def forward(self, x, t, y, drop):
        return 0.3 * x + 0.5 * torch.sin(y[:, :1] + t[:, None].float() / K)


def run(prediction, steps, **kw):
    y = torch.tensor([[0.2], [0.7]])
    opts = dict(sampler="dpmpp2m", ddim_steps=steps, guidance=0.0, clip_x0=False, prediction=prediction, clip=NO_BOX)
    return sample(Toy(), DDPMSchedule(n_steps=K), y, generator=torch.Generator().manual_seed(0), x_dim=D, **opts | kw)


@pytest.mark.parametrize(("prediction", "steps"), sorted(DIFFUSERS))
def test_dpmpp2m_equals_diffusers_full_loop(prediction, steps):
    ref = torch.tensor(DIFFUSERS[(prediction, steps)], dtype=torch.float64)
    got = run(prediction, steps).double()
    assert torch.allclose(got, ref, rtol=3e-5, atol=1e-6), (got - ref).abs().max()


def test_second_order_differs_from_ddim_and_one_step_is_the_clean_estimate():
    y = torch.tensor([[0.2], [0.7]])
    kw = dict(guidance=0.0, clip_x0=False, prediction="v", clip=NO_BOX, x_dim=D)
    sch = DDPMSchedule(n_steps=K)
    draw = lambda sampler, n: sample(  # noqa: E731
        Toy(), sch, y, generator=torch.Generator().manual_seed(0), sampler=sampler, ddim_steps=n, **kw
    )
    assert torch.equal(draw("dpmpp2m", 1), draw("ddim", 1))  # one step: x0 of x_{K-1}, for both
    # first order is DDIM (Lu et al. 2022, Sec. 4.1), and the 2nd of 2 steps is the final, first-order one
    assert torch.allclose(draw("dpmpp2m", 2), draw("ddim", 2), atol=1e-5)
    assert not torch.allclose(draw("dpmpp2m", 5), draw("ddim", 5), atol=1e-4)  # 2M corrects from step 3 on


def test_dpmpp2m_stays_in_the_box_and_is_deterministic():
    lo, hi = torch.full((D,), -0.5), torch.full((D,), 0.5)
    a = run("eps", 8, clip_x0=True, clip=(lo, hi))
    b = run("eps", 8, clip_x0=True, clip=(lo, hi))
    assert torch.equal(a, b) and (a >= lo).all() and (a <= hi).all()


def test_dpmpp2m_steps_are_checked_and_it_is_a_param():
    with pytest.raises(ValueError, match="ddim_steps=0"):
        run("v", 0)
    with pytest.raises(ValueError, match="ddim_steps=51"):
        run("v", K + 1)
    fields = SamplingParams.model_fields["sampler"].annotation.__args__
    assert "dpmpp2m" in fields
