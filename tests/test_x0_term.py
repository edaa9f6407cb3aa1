"""The x0-estimate term (issue 26 item 3): by hand on a 3-step toy, its k_max mask and weights, the registry arm."""

import math

import pytest
import torch
from conftest import train_params

from trajdiff import arms
from trajdiff.arms import Arm, register_arm
from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.diagnostics import gradient_norms
from trajdiff.diffusion.losses import HybridLoss, ViolationTermOptions, hybrid_loss
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.trainer import TrainData, Trainer
from trajdiff.diffusion.x0_term import X0TermOptions, x0_weight
from trajdiff.infra.config import ParamsError, X0TermParams, render_profile, validate

K, B, D, DY = 3, 12, 2, 1
SEED, P = 5, 0.25
OUT = torch.tensor([0.3, -0.6])  # the fixed model output (eps^ or v^) of every row
CURVE = torch.tensor([0.25, 1.0, 2.0])  # mu_GT(k): the term reads only mu_GT(0)


def abars():
    """abar_t of the cosine schedule for K = 3 by scalar arithmetic (beta clipped at 0.999, as lucidrains')."""
    f = [math.cos(((s / K) + 0.008) / 1.008 * math.pi / 2) ** 2 for s in range(K + 1)]
    out, prod = [], 1.0
    for t in range(K):
        prod *= 1 - min(1 - f[t + 1] / f[t], 0.999)
        out.append(prod)
    return out


class Fixed(torch.nn.Module):
    """out = g * OUT for every row (g = 1: the fixed output; a parameter so the term has a gradient)."""

    def __init__(self):
        super().__init__()
        self.g = torch.nn.Parameter(torch.tensor(1.0))

    def forward(self, x, t, y, drop):
        return self.g * OUT.expand(len(x), D)


def linear_v(x, y):
    """A tiny linear violation: V = relu(x_0 - y) + 2 relu(x_1), the part of x outside {x_0 <= y, x_1 <= 0}."""
    return torch.relu(x[:, 0] - y[:, 0]) + 2.0 * torch.relu(x[:, 1])


def data():
    g = torch.Generator().manual_seed(2)
    return torch.rand(B, D, generator=g) * 1.6 - 0.8, torch.rand(B, DY, generator=g)


def draws():
    """hybrid_loss's draws: t, eps, drop mask (the x0 term draws nothing more)."""
    g = torch.Generator().manual_seed(SEED)
    t = torch.randint(0, K, (B,), generator=g)
    return t, torch.randn(B, D, generator=g), torch.rand(B, generator=g) < P


def weight_by_hand(a, weight, snr_max):
    return {"alpha_bar": a, "snr": min(a / (1 - a), snr_max) / snr_max, "none": 1.0}[weight]


def hand(prediction, weight="alpha_bar", scale="mu_gt0", k_max=None, lam=0.2, snr_max=5.0):
    """The loss by scalar arithmetic, row by row: x^0 by the forward relation, clipped, V, w(k), the mean."""
    (x0, y), (t, eps, drop), ab = data(), draws(), abars()
    l_diff, terms, vs = 0.0, [], []
    s = max(CURVE[0].item(), 1e-3) if scale == "mu_gt0" else 1.0
    for b in range(B):
        a = ab[int(t[b])]
        sa, s1 = math.sqrt(a), math.sqrt(1 - a)
        xt = [sa * x0[b, d].item() + s1 * eps[b, d].item() for d in range(D)]
        tgt = [
            eps[b, d].item() if prediction == "eps" else sa * eps[b, d].item() - s1 * x0[b, d].item() for d in range(D)
        ]
        l_diff += sum((OUT[d].item() - tgt[d]) ** 2 for d in range(D)) / (B * D)
        if drop[b] or (k_max is not None and int(t[b]) > k_max):
            continue
        if prediction == "eps":
            x0h = [(xt[d] - s1 * OUT[d].item()) / sa for d in range(D)]
        else:
            x0h = [sa * xt[d] - s1 * OUT[d].item() for d in range(D)]
        x0h = [max(-1.0, min(1.0, v)) for v in x0h]
        v = max(x0h[0] - y[b, 0].item(), 0.0) + 2 * max(x0h[1], 0.0)
        vs.append(v)
        terms.append(weight_by_hand(a, weight, snr_max) * v / s)
    if not terms:
        return dict(loss=l_diff, l_diff=l_diff, l_vio=0.0, ratio_mean=0.0)
    rm = sum(terms) / len(terms)
    return dict(loss=l_diff + lam * rm, l_diff=l_diff, l_vio=sum(vs) / len(vs), ratio_mean=rm)


def loss_of(prediction="eps", rows=False, **options):
    x0, y = data()
    opts = X0TermOptions(**{"lam": 0.2, **options})
    gen = torch.Generator().manual_seed(SEED)
    kw = dict(prediction=prediction, p_uncond=P, violation_fn=linear_v, mu_curve=CURVE, options=opts, rows=rows)
    return hybrid_loss(Fixed(), DDPMSchedule(n_steps=K), x0, y, generator=gen, **kw), gen


def test_the_draws_cover_every_step_kept_and_dropped_rows():
    t, _, drop = draws()
    assert set(t[~drop].tolist()) == {0, 1, 2} and 0 < drop.sum() < B
    a = abars()
    assert torch.allclose(DDPMSchedule(n_steps=K).alpha_bars, torch.tensor(a)) and a[2] < 1e-3 < a[0] < 1


@pytest.mark.parametrize("prediction", ["eps", "v"])
@pytest.mark.parametrize("weight", ["alpha_bar", "snr", "none"])
@pytest.mark.parametrize("scale", ["mu_gt0", "one"])
def test_x0_term_by_hand(prediction, weight, scale):
    got, _ = loss_of(prediction, weight=weight, scale=scale)
    want = hand(prediction, weight, scale)
    assert want["l_vio"] > 0 and want["ratio_mean"] > 0
    for k, v in want.items():
        assert got[k].item() == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert got["floor_frac"].item() == 0.0


@pytest.mark.parametrize("k_max", [0, 1, 2])
def test_k_max_keeps_the_rows_up_to_it_and_averages_over_them(k_max):
    seen = []
    (t, _, drop), x0, y = draws(), *data()
    vf = lambda x, yy: (seen.append(len(x)), linear_v(x, yy))[1]  # noqa: E731
    gen = torch.Generator().manual_seed(SEED)
    opts = X0TermOptions(lam=0.2, k_max=k_max, weight="none")
    got = hybrid_loss(
        Fixed(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=gen,
        p_uncond=P,
        violation_fn=vf,
        mu_curve=CURVE,
        options=opts,
        rows=True,
    )
    assert seen == [int(((t <= k_max) & ~drop).sum())]
    assert torch.equal(got["rows"]["t_kept"], t[~drop & (t <= k_max)])
    assert got["ratio_mean"].item() == pytest.approx(hand("eps", "none", k_max=k_max)["ratio_mean"], rel=1e-5)
    assert got["rows"]["ratio"].mean().item() == pytest.approx(got["ratio_mean"].item())


def test_no_selected_row_leaves_the_plain_loss(monkeypatch):
    t, _, drop = draws()
    monkeypatch.setattr(torch, "randint", lambda *a, **k: torch.full((B,), K - 1))  # every row at the last step
    got, _ = loss_of(k_max=K - 2)
    assert got["loss"].item() == got["l_diff"].item() and got["l_vio"].item() == 0.0


def test_weights():
    sch, t = DDPMSchedule(n_steps=500), torch.arange(500)
    ab = sch.alpha_bars
    assert torch.equal(x0_weight(sch, t, X0TermOptions(weight="alpha_bar")), ab)
    assert torch.equal(x0_weight(sch, t, X0TermOptions(weight="none")), torch.ones(500))
    snr = x0_weight(sch, t, X0TermOptions(weight="snr", snr_max=4.0))
    assert torch.allclose(snr, (ab / (1 - ab)).clamp_max(4.0) / 4.0)
    assert snr[0] == 1.0 and (snr <= 1).all() and (snr.diff() <= 0).all() and snr[-1] < 1e-3
    capped = int((ab / (1 - ab) >= 4.0).sum())  # the first steps, where SNR >= the cap: weight 1
    assert (snr[:capped] == 1).all() and (snr[capped:] < 1).all()


def test_rows_draws_and_the_diagnostics_gradient():
    """rows=True changes nothing; the term draws nothing after the L_diff pass; its per-row shares add up to it."""
    plain, g_plain = loss_of("v", weight="snr")
    got, g = loss_of("v", rows=True, weight="snr")
    assert all(torch.equal(plain[k], got[k]) for k in plain)
    x0, y = data()
    vanilla_gen = torch.Generator().manual_seed(SEED)
    hybrid_loss(Fixed(), DDPMSchedule(n_steps=K), x0, y, generator=vanilla_gen, p_uncond=P)
    assert torch.equal(g.get_state(), g_plain.get_state()) and torch.equal(g.get_state(), vanilla_gen.get_state())
    rows = got["rows"]
    assert rows["lam"] == 0.2 and torch.all(rows["mu"] == CURVE[0])
    assert rows["ratio"].requires_grad and rows["v"].requires_grad and not rows["mu"].requires_grad
    model = Fixed()
    opts = X0TermOptions(lam=0.2, weight="snr")
    out = hybrid_loss(
        model,
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        prediction="v",
        p_uncond=P,
        violation_fn=linear_v,
        mu_curve=CURVE,
        options=opts,
        rows=True,
    )
    (g_term,) = torch.autograd.grad(out["loss"] - out["l_diff"], [model.g], retain_graph=True)
    assert gradient_norms(out["rows"], model.parameters())["g_vio"] == pytest.approx(abs(g_term.item()), rel=1e-5)


def test_options_are_checked():
    with pytest.raises(ValueError, match="unknown x0-term weight"):
        X0TermOptions(weight="sqrt")
    with pytest.raises(ValueError, match="unknown x0-term options"):
        X0TermOptions.of(lam=1.0, mu_mode="curve")
    with pytest.raises(ValueError, match="needs mu_curve"):
        HybridLoss(DDPMSchedule(n_steps=K), violation_fn=linear_v, options=X0TermOptions())
    assert not HybridLoss(DDPMSchedule(n_steps=K), violation_fn=linear_v, options=X0TermOptions(scale="one")).mu_curve
    with pytest.raises(ValueError, match="either as options= or as keywords"):
        HybridLoss(DDPMSchedule(n_steps=K), violation_fn=linear_v, mu_curve=CURVE, options=X0TermOptions(), lam=1.0)
    assert X0TermParams().model_dump() == X0TermOptions().__dict__  # the same keys and defaults
    with pytest.raises(ValueError, match="a loss term needs source 'model'"):
        Arm("both", "Both", "red", "uniform", x0_term=True)


@pytest.fixture
def registry():
    """The arm registry restored after the test (a test's arms, and the arms they derive, leave with it)."""
    saved = dict(arms.ARMS)
    yield arms.ARMS
    arms.ARMS.clear()
    arms.ARMS.update(saved)


def _params(variants, **loss):
    raw = render_profile("smoke")
    raw["variants"] = variants
    raw["loss"].update(loss)
    return validate(raw)


def test_the_paper_terms_params_are_unchanged():
    """The model files of the existing arms record these dumps: the same keys, in the same order."""
    p = _params(["vanilla", "constrained"])
    assert list(p.loss_term("constrained").model_dump()) == [
        "lam",
        "mu_mode",
        "mu_draws",
        "mu_floor",
        "vio_variance",
        "guided",
        "guide_scale",
        "guide_rescale",
    ]
    assert p.loss_term("vanilla") is None and "constrained_x0" not in p.loss  # not in the profiles' variants
    limited = p.loss_term("constrained").model_copy(update={"k_max": 50})  # k_max is dumped only when set
    assert limited.model_dump()["k_max"] == 50
    assert p.loss["vanilla"].model_dump() == {}


def test_the_arm_through_the_registry(registry):
    with pytest.raises(ParamsError, match="loss.constrained_x0 is missing"):
        _params(["vanilla", "constrained_x0"])
    p = _params(["vanilla", "constrained", "constrained_x0"], constrained_x0={"lam": 0.3, "weight": "snr"})
    term = p.loss_term("constrained_x0")
    assert isinstance(term, X0TermParams) and term.lam == 0.3 and term.uses_curve
    assert "constrained_x0_proj" in arms.present(p.variants) and ("constrained_x0", "vanilla") in arms.comparisons(
        arms.present(p.variants)
    )
    with pytest.raises(ParamsError, match=r"loss.constrained_x0.weight"):
        _params(["constrained_x0"], constrained_x0={"weight": "sqrt"})
    with pytest.raises(ParamsError, match=r"loss.constrained_x0.mu_mode"):  # the paper term's keys are not its
        _params(["constrained_x0"], constrained_x0={"mu_mode": "curve"})
    # a renamed copy of the arm: the registry, not the name, gives it the x0 term
    register_arm(Arm("renamed_copy", "Copy", "red", "model", x0_term=True))
    p = _params(["renamed_copy", "constrained"], renamed_copy={"k_max": 50, "scale": "one"})
    for variant, kind in (("renamed_copy", X0TermOptions), ("constrained", ViolationTermOptions)):
        sch = DDPMSchedule(n_steps=p.model.diffusion_steps)
        loss = HybridLoss.from_params(
            sch,
            prediction="v",
            p_uncond=0.1,
            term=p.loss_term(variant),
            violation_fn=linear_v,
            mu_curve=torch.ones(sch.n_steps),
        )
        assert type(loss.opts) is kind and loss.constrained
    assert loss.opts == ViolationTermOptions.of(**p.loss_term("constrained").model_dump())
    copy = HybridLoss.from_params(
        sch, prediction="v", p_uncond=0.1, term=p.loss_term("renamed_copy"), violation_fn=linear_v
    )
    assert copy.opts == X0TermOptions(k_max=50, scale="one")


def _toy_data(n, seed):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(n, DY, generator=g)
    return torch.tanh(y @ torch.linspace(-2, 2, DY * D).view(DY, D) + 0.05 * torch.randn(n, D, generator=g)), y


def test_a_tiny_model_trains_with_the_x0_term():
    torch.manual_seed(0)
    schedule = DDPMSchedule(n_steps=20)
    model = ResMLP(dim=D, cond_dim=DY, width=16, n_blocks=1, cond_hidden=(8, 16))
    opts = X0TermOptions(lam=0.5, weight="snr", k_max=15)
    loss = HybridLoss(
        schedule, prediction="v", violation_fn=linear_v, mu_curve=torch.linspace(0.1, 2.0, 20), options=opts
    )
    (xt, yt), (xv, yv) = _toy_data(64, 0), _toy_data(16, 1)
    trainer = Trainer(
        model, schedule, loss, TrainData(xt, yt, xv, yv), train_params(epochs=3, log_every=2), seed=0, diag_every=2
    )
    out = trainer.fit(progress=False)
    assert out["steps"] == 12 and len(out["diag_history"]) == 6
    assert all(math.isfinite(r["loss"]) and r["ratio_mean"] > 0 and r["loss"] > r["l_diff"] for r in out["history"])
    assert all(r["g_vio"] > 0 and r["n_k200_up"] == 0 for r in out["diag_history"])  # k <= 15 < 200
    assert math.isfinite(out["val"]["ema"]["loss"]) and out["val"]["ema"]["ratio_mean"] > 0
