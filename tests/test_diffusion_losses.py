"""hybrid_loss against a hand computation with a linear model and a quadratic violation."""

import math

import pytest
import torch

from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.losses import ViolationTermOptions, cfg_combine, hybrid_loss
from trajdiff.diffusion.schedule import DDPMSchedule

K, B, D, DY = 10, 8, 3, 2


def abar(t):  # closed form f(t+1)/f(0) of the cosine schedule, t 0-based, K = 10 (no clipped step below K-1)
    f = lambda s: math.cos(((s / K) + 0.008) / 1.008 * math.pi / 2) ** 2
    return f(t + 1) / f(0)


def abar_prev(t):
    return 1.0 if t == 0 else abar(t - 1)


class Linear(torch.nn.Module):
    """out = w * x_t + c * (condition kept): hand-computable, and conditional != null."""

    def __init__(self, w=0.5, c=0.0):
        super().__init__()
        self.w, self.c = torch.nn.Parameter(torch.tensor(w)), c

    def forward(self, x, t, y, drop):
        return self.w * x + self.c * (~drop).float()[:, None]


def quad(x, y):
    return (x**2).sum(1)


def data():
    g = torch.Generator().manual_seed(1)
    return torch.rand(B, D, generator=g) * 2 - 1, torch.rand(B, DY, generator=g)


def draws(seed, p_uncond, mu_draws=0):
    """The documented draw order of hybrid_loss: t, eps, drop, z, mu-noise."""
    g = torch.Generator().manual_seed(seed)
    t = torch.randint(0, K, (B,), generator=g)
    eps = torch.randn(B, D, generator=g)
    drop = torch.rand(B, generator=g) < p_uncond
    z = torch.randn(B, D, generator=g)
    mu_noise = torch.randn(B, mu_draws, D, generator=g) if mu_draws else None
    return t, eps, drop, z, mu_noise


SEED, P = 3, 0.4


def test_draws_have_kept_and_dropped_rows():
    _, _, drop, _, _ = draws(SEED, P)
    assert 0 < drop.sum() < B


def hand(prediction, mu_of_row, w=0.5, lam=0.1, floor=1e-3, variance="beta", k_max=None):
    """Loss by scalar arithmetic, row by row (k_max: the term only on rows with t <= k_max)."""
    x0, y = data()
    t, eps, drop, z, _ = draws(SEED, P)
    l_diff, ratios, vs, floored = 0.0, [], [], []
    for b in range(B):
        tb = int(t[b])
        a, s = math.sqrt(abar(tb)), math.sqrt(1 - abar(tb))
        beta = 1 - abar(tb) / abar_prev(tb)
        for d in range(D):
            xt = a * x0[b, d].item() + s * eps[b, d].item()
            out = w * xt
            tgt = eps[b, d].item() if prediction == "eps" else a * eps[b, d].item() - s * x0[b, d].item()
            l_diff += (out - tgt) ** 2 / (B * D)
        if drop[b] or (k_max is not None and tb > k_max):
            continue
        v = 0.0
        for d in range(D):
            xt = a * x0[b, d].item() + s * eps[b, d].item()
            out = w * xt
            e = out if prediction == "eps" else s * xt + a * out
            sig = math.sqrt(beta if variance == "beta" else beta * (1 - abar_prev(tb)) / (1 - abar(tb)))
            xp = (xt - beta / s * e) / math.sqrt(1 - beta) + (sig * z[b, d].item() if tb > 0 else 0.0)
            v += max(-1.0, min(1.0, xp)) ** 2
        mu = mu_of_row(b, tb)
        vs.append(v)
        ratios.append(v / max(mu, floor))
        floored.append(mu < floor)
    rm = sum(ratios) / len(ratios)
    return dict(
        loss=l_diff + lam * rm,
        l_diff=l_diff,
        l_vio=sum(vs) / len(vs),
        ratio_mean=rm,
        floor_frac=sum(floored) / len(floored),
    )


CURVE = 0.5 + 0.1 * torch.arange(K, dtype=torch.float32)


@pytest.mark.parametrize("prediction", ["eps", "v"])
@pytest.mark.parametrize("mu_lag", [0, 1])
def test_hybrid_loss_curve_by_hand(prediction, mu_lag):
    x0, y = data()
    got = hybrid_loss(
        Linear(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        prediction=prediction,
        p_uncond=P,
        violation_fn=quad,
        lam=0.1,
        mu_curve=CURVE,
        mu_lag=mu_lag,
    )
    want = hand(prediction, lambda b, t: CURVE[max(t - mu_lag, 0)].item())
    for k, v in want.items():
        assert got[k].item() == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert got["loss"].item() == pytest.approx(got["l_diff"].item() + 0.1 * got["ratio_mean"].item(), rel=1e-6)


@pytest.mark.parametrize("k_max", [2, 6])
def test_k_max_restricts_the_term_to_small_steps_by_hand(k_max):
    """k_max: V / mu_GT averaged over the kept rows with t <= k_max only; the draws are those of the paper's term."""
    x0, y = data()
    t, _, drop, _, _ = draws(SEED, P)
    assert 0 < int(((t <= k_max) & ~drop).sum()) < int((~drop).sum())  # the mask removes some kept rows, not all
    kw = dict(prediction="v", p_uncond=P, violation_fn=quad, lam=0.1, mu_curve=CURVE, rows=True)
    g, g_paper = torch.Generator().manual_seed(SEED), torch.Generator().manual_seed(SEED)
    got = hybrid_loss(Linear(), DDPMSchedule(n_steps=K), x0, y, generator=g, k_max=k_max, **kw)
    hybrid_loss(Linear(), DDPMSchedule(n_steps=K), x0, y, generator=g_paper, **kw)
    want = hand("v", lambda b, tb: CURVE[max(tb - 1, 0)].item(), k_max=k_max)
    for key, v in want.items():
        assert got[key].item() == pytest.approx(v, rel=1e-5, abs=1e-6), key
    assert torch.equal(got["rows"]["t_kept"], t[~drop & (t <= k_max)])
    assert torch.equal(g.get_state(), g_paper.get_state())
    with pytest.raises(ValueError, match="k_max must be >= 0"):
        ViolationTermOptions(k_max=-1)


@pytest.mark.parametrize("mu_mode", ["curve", "per_sample"])
def test_rows_are_the_loss_per_row_and_change_nothing(mu_mode):
    """rows=True: the same loss and draws; per-row t, sq_err (mean = L_diff), and over kept rows t, V, mu, V / mu."""
    x0, y = data()
    kw = dict(prediction="v", p_uncond=P, violation_fn=quad, lam=0.3, mu_curve=CURVE, mu_mode=mu_mode, mu_draws=3)
    gen = lambda: torch.Generator().manual_seed(SEED)  # noqa: E731
    g_plain, g = gen(), gen()
    plain = hybrid_loss(Linear(), DDPMSchedule(n_steps=K), x0, y, generator=g_plain, **kw)
    got = hybrid_loss(Linear(), DDPMSchedule(n_steps=K), x0, y, generator=g, rows=True, **kw)
    assert "rows" not in plain and all(torch.equal(plain[k], got[k]) for k in plain)
    assert torch.equal(g.get_state(), g_plain.get_state())  # the same draws, no more
    t, _, drop, _, _ = draws(SEED, P)
    rows = got["rows"]
    assert rows["lam"] == 0.3 and torch.equal(rows["t"], t) and torch.equal(rows["t_kept"], t[~drop])
    assert rows["sq_err"].mean().item() == pytest.approx(got["l_diff"].item(), rel=1e-6)
    assert rows["ratio"].mean().item() == got["ratio_mean"].item() and rows["v"].mean().item() == got["l_vio"].item()
    assert torch.allclose(rows["ratio"], rows["v"] / rows["mu"].clamp_min(1e-3))
    assert rows["ratio"].requires_grad and rows["sq_err"].requires_grad and not rows["mu"].requires_grad
    vanilla = hybrid_loss(Linear(), DDPMSchedule(n_steps=K), x0, y, generator=gen(), p_uncond=P, rows=True)
    assert vanilla["rows"]["lam"] == 0.0 and len(vanilla["rows"]["t_kept"]) == 0 and len(vanilla["rows"]["t"]) == B


def test_floor_fraction():
    curve = torch.where(torch.arange(K) < 5, torch.tensor(1e-5), torch.tensor(2.0))
    x0, y = data()
    got = hybrid_loss(
        Linear(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=P,
        violation_fn=quad,
        mu_curve=curve,
        mu_floor=1e-3,
    )
    want = hand("eps", lambda b, t: curve[max(t - 1, 0)].item())
    t, _, drop, _, _ = draws(SEED, P)
    frac = ((t[~drop] - 1).clamp_min(0) < 5).float().mean().item()
    assert 0 < frac < 1
    assert got["floor_frac"].item() == pytest.approx(frac) == pytest.approx(want["floor_frac"])
    assert got["ratio_mean"].item() == pytest.approx(want["ratio_mean"], rel=1e-5)


def test_posterior_variance_option():
    x0, y = data()
    got = hybrid_loss(
        Linear(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=P,
        violation_fn=quad,
        mu_curve=CURVE,
        vio_variance="posterior",
    )
    want = hand("eps", lambda b, t: CURVE[max(t - 1, 0)].item(), variance="posterior")
    assert got["ratio_mean"].item() == pytest.approx(want["ratio_mean"], rel=1e-5)


def test_dropped_rows_excluded():
    x0, y = data()
    seen = []
    vf = lambda x, yy: (seen.append(len(x)), quad(x, yy))[1]
    _, _, drop, _, _ = draws(SEED, P)
    hybrid_loss(
        Linear(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=P,
        violation_fn=vf,
        mu_curve=CURVE,
    )
    assert seen == [int((~drop).sum())]
    out = hybrid_loss(
        Linear(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=1.0,
        violation_fn=vf,
        mu_curve=CURVE,
    )
    assert out["loss"].item() == out["l_diff"].item() and out["l_vio"].item() == 0.0


def test_vanilla_and_determinism():
    x0, y = data()
    m, sch = Linear(), DDPMSchedule(n_steps=K)
    a = hybrid_loss(m, sch, x0, y, generator=torch.Generator().manual_seed(5))
    b = hybrid_loss(m, sch, x0, y, generator=torch.Generator().manual_seed(5))
    c = hybrid_loss(m, sch, x0, y, generator=torch.Generator().manual_seed(6))
    assert a["loss"].item() == b["loss"].item() != c["loss"].item()
    assert a["l_vio"].item() == a["ratio_mean"].item() == a["floor_frac"].item() == 0.0


def test_per_sample_mu_by_hand():
    x0, y = data()
    M = 4
    calls = []
    vf = lambda x, yy: (calls.append(tuple(x.shape)), quad(x, yy))[1]
    got = hybrid_loss(
        Linear(),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=P,
        violation_fn=vf,
        mu_mode="per_sample",
        mu_draws=M,
    )
    t, eps, drop, z, mu_noise = draws(SEED, P, mu_draws=M)
    n = int((~drop).sum())
    assert calls == [(n, D), (n * M, D)]  # x~ rows, then ONE batch of n * M ground-truth draws

    def mu_of_row(b, tb):
        tm = max(tb - 1, 0)
        vals = [
            sum(
                max(
                    -1.0,
                    min(
                        1.0, math.sqrt(abar(tm)) * x0[b, d].item() + math.sqrt(1 - abar(tm)) * mu_noise[b, j, d].item()
                    ),
                )
                ** 2
                for d in range(D)
            )
            for j in range(M)
        ]
        return sum(vals) / M

    want = hand("eps", mu_of_row)
    assert got["ratio_mean"].item() == pytest.approx(want["ratio_mean"], rel=1e-5)
    assert got["loss"].item() == pytest.approx(want["loss"], rel=1e-5)


def test_guided_variant_by_hand():
    """Authors' variant: guided out = (s+1) out_c - s out_u = w x + (s+1) c, clipped x0, posterior variance."""
    x0, y = data()
    w, c, s = 0.5, 0.2, 6.0
    got = hybrid_loss(
        Linear(w, c),
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=P,
        violation_fn=quad,
        mu_curve=CURVE,
        guided=True,
        guide_scale=s,
        guide_rescale=0.0,
    )
    t, eps, drop, z, _ = draws(SEED, P)
    ratios = []
    for b in torch.nonzero(~drop).flatten().tolist():
        tb = int(t[b])
        ab, abp = abar(tb), abar_prev(tb)
        beta = 1 - ab / abp
        v = 0.0
        for d in range(D):
            xt = math.sqrt(ab) * x0[b, d].item() + math.sqrt(1 - ab) * eps[b, d].item()
            e = w * xt + (s + 1) * c
            x0h = max(-1.0, min(1.0, (xt - math.sqrt(1 - ab) * e) / math.sqrt(ab)))
            mean = beta * math.sqrt(abp) / (1 - ab) * x0h + (1 - abp) * math.sqrt(1 - beta) / (1 - ab) * xt
            xp = mean + (math.sqrt(beta * (1 - abp) / (1 - ab)) * z[b, d].item() if tb > 0 else 0.0)
            v += max(-1.0, min(1.0, xp)) ** 2
        ratios.append(v / CURVE[max(tb - 1, 0)].item())
    assert got["ratio_mean"].item() == pytest.approx(sum(ratios) / len(ratios), rel=1e-5)


def test_cfg_rescale():
    g = torch.Generator().manual_seed(0)
    oc, ou = torch.randn(3, 7, generator=g), torch.randn(3, 7, generator=g)
    guided = cfg_combine(oc, ou, 4.0)
    assert torch.allclose(guided, 5 * oc - 4 * ou)
    full = cfg_combine(oc, ou, 4.0, rescale=1.0)
    assert torch.allclose(full.std(1), oc.std(1), rtol=1e-5)
    half = cfg_combine(oc, ou, 4.0, rescale=0.7)
    assert torch.allclose(half, 0.7 * full + 0.3 * guided, atol=1e-6)


def test_violation_gradient_reaches_network():
    torch.manual_seed(0)
    m = ResMLP(dim=D, cond_dim=DY, width=16, n_blocks=1, cond_hidden=(8, 16))
    x0, y = data()
    out = hybrid_loss(
        m,
        DDPMSchedule(n_steps=K),
        x0,
        y,
        generator=torch.Generator().manual_seed(SEED),
        p_uncond=P,
        violation_fn=quad,
        mu_curve=CURVE,
        prediction="v",
    )
    out["ratio_mean"].backward()  # the violation term alone
    grads = [p.grad for p in m.parameters() if p.grad is not None]
    assert grads and sum(g.abs().sum().item() for g in grads) > 0
    assert m.out[-1].weight.grad.abs().sum() > 0


def test_errors():
    x0, y = data()
    sch, m, g = DDPMSchedule(n_steps=K), Linear(), torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="prediction"):
        hybrid_loss(m, sch, x0, y, generator=g, prediction="x0")
    with pytest.raises(ValueError, match="mu_mode"):
        hybrid_loss(m, sch, x0, y, generator=g, violation_fn=quad, mu_mode="mean")
    with pytest.raises(ValueError, match="mu_curve"):
        hybrid_loss(m, sch, x0, y, generator=g, violation_fn=quad)
    with pytest.raises(ValueError, match="shape"):
        hybrid_loss(m, sch, x0, y, generator=g, violation_fn=quad, mu_curve=torch.ones(K + 1))
