"""An arm with both terms (issue 26 item 5): the loss by hand, its params, per-problem options, the registry arm."""

import pytest
import torch
from test_x0_term import CURVE, SEED, Fixed, K, P, _params, data, hand, linear_v

from trajdiff import arms
from trajdiff.diffusion.losses import HybridLoss, ViolationTermOptions, hybrid_loss
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.x0_term import X0TermOptions
from trajdiff.infra.config import ParamsError, ViolationTermParams, render_profile, validate

PAPER = dict(lam=0.1, mu_mode="curve")
CONSTRAINED = dict(
    lam=0.1,
    mu_mode="per_sample",
    mu_draws=8,
    mu_floor=1e-3,
    vio_variance="beta",
    guided=False,
    guide_scale=6.0,
    guide_rescale=0.7,
)


def _loss(prediction, options):
    x0, y = data()
    gen = torch.Generator().manual_seed(SEED)
    kw = dict(prediction=prediction, p_uncond=P, violation_fn=linear_v, mu_curve=CURVE, options=options)
    return hybrid_loss(Fixed(), DDPMSchedule(n_steps=K), x0, y, generator=gen, **kw), gen


@pytest.mark.parametrize("prediction", ["eps", "v"])
def test_both_terms_add_the_x0_term_by_hand_to_the_papers(prediction):
    """loss = the paper-term loss (same draws) + lam_x0 * mean(w V(clip x^0) / s), the x0 mean by scalar arithmetic."""
    paper, g_paper = _loss(prediction, ViolationTermOptions(**PAPER))
    both, g_both = _loss(prediction, ViolationTermOptions(**PAPER, x0=X0TermOptions(lam=0.2)))
    want = hand(prediction)["ratio_mean"]  # the x0 term's mean over the kept rows, by hand (test_x0_term)
    assert want > 0 and paper["ratio_mean"].item() > 0
    assert both["x0_ratio_mean"].item() == pytest.approx(want, rel=1e-5)
    assert both["loss"].item() == pytest.approx(paper["loss"].item() + 0.2 * want, rel=1e-5)
    for key in ("l_diff", "l_vio", "ratio_mean", "floor_frac"):  # the x0 term draws nothing: the paper's part stays
        assert both[key].item() == paper[key].item(), key
    assert torch.equal(g_both.get_state(), g_paper.get_state())
    assert paper["x0_ratio_mean"].item() == 0.0


def test_both_terms_options_from_a_dump_and_the_curve_they_need():
    opts = ViolationTermOptions.of(**CONSTRAINED, x0={"lam": 1e-3, "weight": "snr"})
    assert opts.x0 == X0TermOptions(lam=1e-3, weight="snr") and opts.needs_curve  # per_sample, but x0 reads mu_GT(0)
    assert not ViolationTermOptions.of(**CONSTRAINED, x0={"scale": "one"}).needs_curve
    with pytest.raises(ValueError, match="needs mu_curve"):
        HybridLoss(DDPMSchedule(n_steps=K), violation_fn=linear_v, options=opts)
    with pytest.raises(ValueError, match="unknown x0-term options"):
        ViolationTermOptions.of(**CONSTRAINED, x0={"mu_mode": "curve"})


def test_the_arm_with_both_terms_through_the_registry():
    variants = ["vanilla", "constrained", "constrained_both"]
    assert arms.ARMS["constrained_both"].violation_term and arms.ARMS["constrained_both"].x0_term
    raw = render_profile("smoke")
    assert raw["loss"]["constrained_both"]["x0"] and "constrained_both" not in raw["variants"]  # the profiles have it
    del raw["loss"]["constrained_both"]
    with pytest.raises(ParamsError, match="loss.constrained_both is missing"):
        validate({**raw, "variants": variants})
    with pytest.raises(ParamsError, match="loss.constrained_both.x0: arm 'constrained_both' has both terms"):
        _params(variants, constrained_both=CONSTRAINED)
    with pytest.raises(ParamsError, match="loss.constrained.x0: arm 'constrained' is registered without"):
        _params(variants, constrained={**CONSTRAINED, "x0": {}}, constrained_both={**CONSTRAINED, "x0": {}})
    p = _params(variants, constrained_both={**CONSTRAINED, "x0": {}})
    term = p.loss_term("constrained_both")
    assert isinstance(term, ViolationTermParams) and term.x0.lam == 3e-4 and term.uses_curve
    assert list(term.model_dump()) == [*CONSTRAINED, "x0"] and term.model_dump()["x0"]["lam"] == 3e-4
    present = arms.present(p.variants)
    assert "constrained_both_proj" in present and "constrained_both_guided" in present
    assert {("constrained_both", "vanilla"), ("constrained_both", "constrained")} <= set(arms.comparisons(present))
    loss = HybridLoss.from_params(
        DDPMSchedule(n_steps=K), prediction="v", p_uncond=0.1, term=term, violation_fn=linear_v, mu_curve=CURVE
    )
    assert loss.opts == ViolationTermOptions(**CONSTRAINED, x0=X0TermOptions())


def test_per_problem_loss_options():
    """loss.<arm>.per_problem.<problem> overrides the arm's keys for that problem (x0: the whole x0 mapping); a
    model's dump records the options it trained with, not the map."""
    both = {**CONSTRAINED, "x0": {"lam": 3e-4}, "per_problem": {"twocar": {"x0": {"lam": 1e-3}}}}
    p = _params(["vanilla", "constrained", "constrained_both"], constrained_both=both)
    assert p.loss_term("constrained_both", "twocar").x0.lam == 1e-3
    assert p.loss_term("constrained_both", "tabletop").x0.lam == 3e-4 == p.loss_term("constrained_both").x0.lam
    assert "per_problem" not in p.loss_term("constrained_both", "twocar").model_dump()
    x0 = _params(["vanilla", "constrained_x0"], constrained_x0={"per_problem": {"tabletop": {"lam": 0.0}}})
    assert x0.loss_term("constrained_x0", "tabletop").lam == 0.0
    assert x0.loss_term("constrained_x0", "twocar").lam == 3e-4
    with pytest.raises(ParamsError, match=r"per_problem.twocar.x0.lam"):
        _params(["constrained_both"], constrained_both={**both, "per_problem": {"twocar": {"x0": {"lam": -1}}}})
    with pytest.raises(ParamsError, match=r"loss.constrained_both.per_problem has unknown problems \['two_car'\]"):
        _params(["constrained_both"], constrained_both={**both, "per_problem": {"two_car": {"x0": {"lam": 0.1}}}})
    with pytest.raises(ParamsError, match=r"x0.per_problem: give a problem's x0 options as per_problem.<problem>.x0"):
        _params(["constrained_both"], constrained_both={**CONSTRAINED, "x0": {"per_problem": {"twocar": {"lam": 1}}}})
    with pytest.raises(ParamsError, match=r"per_problem.twocar.lamda"):
        _params(["constrained"], constrained={**CONSTRAINED, "per_problem": {"twocar": {"lamda": 0.3}}})
