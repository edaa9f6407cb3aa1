"""The gt_violation stage's figures: the corruption panels (paper Figs. 5-6) fit a schedule of any length."""

import pytest
import torch

from trajdiff.dataset.generate import load_split, normalisation_from
from trajdiff.dataset.gt_violation import CORRUPTION_STEPS, plot_corruption
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.io import new_figure
from trajdiff.problems import get_problem


@pytest.mark.parametrize("n_steps, steps", [(500, CORRUPTION_STEPS), (100, (0, 2, 10, 20, 40, 69, 99)), (2, (0, 1))])
def test_corruption_panels_scale_to_the_schedule(n_steps, steps, small_data):
    """A schedule shorter than 500 steps used to index past its end (model.diffusion_steps: 100 crashed the stage)."""
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    x, p, _ = load_split(problem, small_data["tabletop"], "train")
    fig = new_figure()
    gen = torch.Generator().manual_seed(0)
    plot_corruption(fig, problem, norm, DDPMSchedule(n_steps=n_steps), x[0], p[0], generator=gen)
    assert [int(ax.get_title().split("\n")[0].removeprefix("k=")) for ax in fig.axes] == list(steps)
