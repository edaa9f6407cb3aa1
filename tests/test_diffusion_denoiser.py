"""Denoiser shapes, CFG null handling, parameter counts, factory and EMA."""

import pytest
import torch

from trajdiff.diffusion.denoiser import EMA, ResMLP, UNet1D, build_denoiser, count_parameters

SMALL = dict(base_width=8, mults=(1, 2, 4), cond_hidden=(16, 32))


def _inputs(B, D, dy, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(B, D, generator=g),
        torch.randint(0, 500, (B,), generator=g),
        torch.rand(B, dy, generator=g),
        torch.tensor([True, False] * (B // 2)),
    )


@pytest.mark.parametrize("N,C,dy", [(80, 2, 14), (40, 4, 6), (10, 3, 4)])  # (10, 3): length padded 10 -> 12
def test_unet_shapes_and_grad(N, C, dy):
    torch.manual_seed(0)
    m = UNet1D(n_steps=N, channels=C, cond_dim=dy, **SMALL)
    assert m.pad == (-N) % 4
    x, t, y, drop = _inputs(4, 1 + N * C, dy)
    out = m(x, t, y, drop)
    assert out.shape == (4, 1 + N * C) and torch.isfinite(out).all()
    out.square().mean().backward()
    assert all(p.grad is not None for p in m.parameters() if p is not m.cond.null)


def test_unet_rows_independent_and_layout():
    torch.manual_seed(0)
    m = UNet1D(n_steps=40, channels=4, cond_dim=6, **SMALL)
    x, t, y, drop = _inputs(4, 161, 6)
    full = m(x, t, y, drop)
    assert torch.allclose(full[1:2], m(x[1:2], t[1:2], y[1:2], drop[1:2]), atol=1e-5)  # GroupNorm is per sample
    # a change of the control at step n=0 of channel 0 (flat index 1) changes the output locally more than far away
    x2 = x.clone()
    x2[:, 1] += 1.0
    d = (m(x2, t, y, drop) - full).abs()[:, 1:].view(4, 40, 4).mean((0, 2))
    assert d[:3].mean() > d[-10:].mean()


@pytest.mark.parametrize("kind", ["unet", "mlp"])
def test_null_token(kind):
    torch.manual_seed(0)
    make = lambda nt: build_denoiser(
        kind=kind,
        x_dim=21,
        n_steps=10,
        channels=2,
        cond_dim=5,
        null_token=nt,
        **(SMALL if kind == "unet" else dict(width=16, n_blocks=2, cond_hidden=(16, 32))),
    )
    x, t, y, _ = _inputs(2, 21, 5)
    y2 = torch.rand(2, 5)
    on = torch.ones(2, dtype=torch.bool)
    m = make("learned")
    assert torch.equal(m(x, t, y, on), m(x, t, y2, on))  # dropped rows ignore y
    assert not torch.allclose(m(x, t, y, ~on), m(x, t, y2, ~on))
    assert torch.equal(m(x, t, y, ~on), m(x, t, y, None))
    mz = make("zeros")
    assert mz.cond.null is None
    assert torch.allclose(mz(x, t, y, on), mz(x, t, torch.zeros_like(y), ~on), atol=1e-6)  # authors: y -> 0
    with pytest.raises(ValueError):
        make("mask")


def test_paper_width_parameter_count():
    m = UNet1D(n_steps=80, channels=2, cond_dim=14, base_width=128, mults=(4, 4, 8))
    n = count_parameters(m)
    print(f"paper-width UNet1D parameters: {n:,}")
    assert n == 71_634_051  # authors' code with linear attention: ~74 M
    assert count_parameters(UNet1D(n_steps=80, channels=2, cond_dim=14, base_width=32, mults=(1, 2, 4))) == 2_179_427


def test_resmlp_parameter_count_by_hand():
    w, D, dy, nb = 384, 161, 14, 4
    lin = lambda i, o: i * o + o
    want = (
        lin(128, w)
        + lin(w, w)  # step embedding MLP
        + lin(dy, 256)
        + lin(256, 512)
        + 512  # condition MLP + learned null
        + lin(w + 512, w)
        + lin(D, w)  # embedding projection, input
        + nb * (2 * w + lin(w, 2 * w) + 2 * lin(w, w))  # blocks: LayerNorm, FiLM, two linears
        + 2 * w
        + lin(w, D)
    )  # output LayerNorm + linear
    m = ResMLP(dim=D, cond_dim=dy, width=w, n_blocks=nb)
    assert count_parameters(m) == want == 3_171_233
    out = m(*_inputs(4, D, dy))
    assert out.shape == (4, D)


def test_build_denoiser_errors():
    with pytest.raises(ValueError):
        build_denoiser(kind="unet", x_dim=160, n_steps=80, channels=2, cond_dim=14)
    with pytest.raises(ValueError):
        build_denoiser(kind="transformer", x_dim=161, n_steps=80, channels=2, cond_dim=14)
    assert isinstance(build_denoiser(kind="mlp", x_dim=161, n_steps=80, channels=2, cond_dim=14, width=16), ResMLP)


def test_ema():
    lin = torch.nn.Linear(2, 1)
    with torch.no_grad():
        lin.weight.fill_(1.0)
        lin.bias.fill_(0.0)
    ema = EMA(lin, decay=0.9)
    with torch.no_grad():
        lin.weight.fill_(3.0)
        lin.bias.fill_(1.0)
    ema.update(lin)  # 0.9 * 1 + 0.1 * 3 = 1.2 ; 0.9 * 0 + 0.1 * 1 = 0.1
    ema.update(lin)  # 0.9 * 1.2 + 0.3 = 1.38 ; 0.09 + 0.1 = 0.19
    assert torch.allclose(ema.shadow["weight"], torch.full((1, 2), 1.38))
    assert torch.allclose(ema.shadow["bias"], torch.tensor([0.19]))
    other = torch.nn.Linear(2, 1)
    ema.copy_to(other)
    assert torch.equal(other.weight, ema.shadow["weight"])
    ema2 = EMA(torch.nn.Linear(2, 1), decay=0.5)
    ema2.load_state_dict(ema.state_dict())
    assert ema2.decay == 0.9 and torch.equal(ema2.shadow["bias"], ema.shadow["bias"])
