"""The violation term's diagnostics: buckets by hand, gradient norms on a linear toy, a tiny run left unchanged."""

import math

import pytest
import torch
from conftest import train_params

from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.diagnostics import (
    BUCKET_EDGES,
    GRADS,
    STATS,
    bucket_labels,
    bucket_of,
    bucket_sums,
    diag_columns,
    diag_row,
    gradient_norms,
)
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.diffusion.trainer import TrainData, Trainer
from trajdiff.modeling.training import write_diagnostics


def test_buckets_by_hand():
    assert BUCKET_EDGES == (10, 50, 200)
    assert bucket_labels() == ("k0_10", "k10_50", "k50_200", "k200_up")
    t = torch.tensor([0, 9, 10, 49, 50, 199, 200, 499])
    assert bucket_of(t).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    assert bucket_of(torch.tensor([0, 2, 3, 7]), (3,)).tolist() == [0, 0, 1, 1]
    assert bucket_labels((3,)) == ("k0_3", "k3_up")
    cols = diag_columns()
    assert cols[:4] == ("step", "g_vio", "g_diff", "g_ratio") and len(cols) == 4 + 4 * (len(STATS) + len(GRADS))
    assert "ratio_k0_10" in cols and "mu_k200_up" in cols and "g_ratio_k50_200" in cols


def test_bucket_sums_and_row_by_hand():
    rows = dict(
        t_kept=torch.tensor([3, 12, 250, 7]),
        ratio=torch.tensor([1.0, 2.0, 3.0, 5.0]),
        mu=torch.tensor([0.5, 1e-4, 2.0, 1.5]),
        v=torch.tensor([0.5, 2e-3, 6.0, 7.5]),
    )
    sums = bucket_sums(rows, mu_floor=1e-3)
    want = [[2, 6.0, 2.0, 8.0, 0], [1, 2.0, 1e-4, 2e-3, 1], [0, 0, 0, 0, 0], [1, 3.0, 2.0, 6.0, 0]]
    assert torch.allclose(sums, torch.tensor(want))
    grads = {k: 1.0 for k in GRADS} | {f"{g}_{b}": 0.5 for g in GRADS for b in bucket_labels()}
    row = diag_row(40, sums.flatten().tolist(), grads)
    assert set(row) == set(diag_columns()) and row["step"] == 40
    assert row["n_k0_10"] == 2 and row["ratio_k0_10"] == 3.0 and row["mu_k0_10"] == 1.0 and row["v_k0_10"] == 4.0
    assert row["floor_k10_50"] == 1.0 and row["floor_k0_10"] == 0.0
    assert row["n_k50_200"] == 0 and math.isnan(row["ratio_k50_200"]) and math.isnan(row["mu_k50_200"])


class Affine(torch.nn.Module):
    """f(x) = W x + c: every gradient below is a closed-form sum over rows."""

    def __init__(self, D):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.W = torch.nn.Parameter(torch.randn(D, D, generator=g, dtype=torch.float64))
        self.c = torch.nn.Parameter(torch.randn(D, generator=g, dtype=torch.float64))
        self.unused = torch.nn.Parameter(torch.ones(2, dtype=torch.float64))  # reached by neither part: zero grad

    def forward(self, x):
        return x @ self.W.T + self.c


def test_gradient_norms_against_the_closed_form():
    B, D, lam = 6, 3, 0.3
    g = torch.Generator().manual_seed(1)
    x, target = torch.randn(B, D, generator=g, dtype=torch.float64), torch.randn(B, D, generator=g, dtype=torch.float64)
    t = torch.tensor([3, 12, 60, 250, 7, 300])  # buckets 0, 1, 2, 3, 0, 3
    keep = torch.tensor([True, True, False, True, True, False])  # no kept row in bucket 2
    mu = torch.tensor([0.5, 2.0, 1.0, 4.0, 0.25, 1.0], dtype=torch.float64)
    model = Affine(D)
    f = model(x)
    rows = dict(
        t=t,
        sq_err=(f - target).pow(2).mean(1),
        lam=lam,
        t_kept=t[keep],
        ratio=f[keep].pow(2).sum(1) / mu[keep],  # V = ||f||^2, divided by mu_GT
    )
    got = gradient_norms(rows, model.parameters())
    assert model.W.grad is None and model.c.grad is None  # nothing accumulated for the training step

    n = int(keep.sum())
    f, r = f.detach(), (f - target).detach()

    def norm(coef, vecs, idx):  # ||grad_W|| and ||grad_c|| of sum_i coef_i <vec_i, W x_i + c>: outer products
        gW = sum((coef[i] * torch.outer(vecs[i], x[i]) for i in idx), torch.zeros(D, D, dtype=torch.float64))
        gc = sum((coef[i] * vecs[i] for i in idx), torch.zeros(D, dtype=torch.float64))
        return math.sqrt(float(gW.pow(2).sum() + gc.pow(2).sum()))

    c_diff = torch.full((B,), 2.0 / (D * B), dtype=torch.float64)  # d/df of sq_err_i / B = 2 r_i / (D B)
    c_vio = lam / n * 2.0 / mu  # d/df of lam / n * ||f_i||^2 / mu_i = lam / n * 2 f_i / mu_i
    kept_rows = [i for i in range(B) if keep[i]]
    for b, label in enumerate(bucket_labels()):
        rows_b = [i for i in range(B) if int(bucket_of(t[i : i + 1])) == b]
        want_diff = norm(c_diff, r, rows_b)
        want_vio = norm(c_vio, f, [i for i in rows_b if i in kept_rows])
        assert got[f"g_diff_{label}"] == pytest.approx(want_diff, rel=1e-10)
        assert got[f"g_vio_{label}"] == pytest.approx(want_vio, rel=1e-10, abs=1e-14)
    assert got["g_vio_k50_200"] == 0.0 and got["g_ratio_k50_200"] == 0.0
    assert got["g_diff"] == pytest.approx(norm(c_diff, r, range(B)), rel=1e-10)
    assert got["g_vio"] == pytest.approx(norm(c_vio, f, kept_rows), rel=1e-10)
    assert got["g_ratio"] == pytest.approx(got["g_vio"] / got["g_diff"])


# ---- a tiny training run -------------------------------------------------------------------------------------------
D, DY, K = 9, 3, 300  # K above the last edge: every bucket is drawn


def _data(n, seed):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(n, DY, generator=g)
    return torch.tanh(y @ torch.linspace(-2, 2, DY * D).view(DY, D) + 0.05 * torch.randn(n, D, generator=g)), y


def _trainer(diag_every, checkpoint_path=None, **train):
    torch.manual_seed(0)
    model = ResMLP(dim=D, cond_dim=DY, width=32, n_blocks=2, cond_hidden=(16, 32))
    schedule = DDPMSchedule(n_steps=K)
    quad = lambda x, y: (x**2).sum(1) + 0.1 * y.sum(1)  # noqa: E731
    loss = HybridLoss(schedule, prediction="v", violation_fn=quad, mu_mode="per_sample", mu_draws=2, lam=0.5)
    (xt, yt), (xv, yv) = _data(64, 0), _data(16, 1)
    params = train_params(**{"epochs": 4, "log_every": 2, **train})
    kw = dict(seed=0, diag_every=diag_every, checkpoint_path=checkpoint_path)
    return Trainer(model, schedule, loss, TrainData(xt, yt, xv, yv), params, **kw)


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_tiny_run_logs_diagnostics_and_trains_bit_identically(tmp_path):
    on, off = _trainer(3), _trainer(0)
    r_on, r_off = on.fit(progress=False), off.fit(progress=False)
    assert r_off["diag_history"] == [] and r_on["steps"] == 16
    rows = r_on["diag_history"]
    assert [r["step"] for r in rows] == [3, 6, 9, 12, 15]
    for r in rows:
        assert set(r) == set(diag_columns())
        assert 0 < sum(r[f"n_{b}"] for b in bucket_labels()) <= 3 * 16  # the kept rows of the window's 3 batches
        assert r["g_vio"] > 0 and r["g_diff"] > 0 and r["g_ratio"] == r["g_vio"] / r["g_diff"]
    # the diagnostics draw nothing and leave the gradients alone: the same weights, EMA, logs and validation
    (raw_on, ema_on), (raw_off, ema_off) = on.state_dicts(), off.state_dicts()
    assert _same(raw_on, raw_off) and _same(ema_on, ema_off)
    assert r_on["history"] == r_off["history"] and r_on["val_history"] == r_off["val_history"]
    assert torch.equal(on.gen.get_state(), off.gen.get_state())

    csv, png = tmp_path / "m_diag.csv", tmp_path / "m_diag.png"
    write_diagnostics(rows, csv, png, title="toy", edges=on.diag_edges)
    lines = csv.read_text().splitlines()
    assert lines[0] == ",".join(diag_columns()) and len(lines) == 1 + len(rows)
    assert lines[1].split(",")[0] == "3"
    assert png.read_bytes()[:4] == b"\x89PNG"
    write_diagnostics([], csv, png, title="none yet", edges=on.diag_edges)  # a run shorter than diag_every
    assert csv.read_text() == ",".join(diag_columns()) + "\n" and png.exists()


def _rows_equal(a, b):  # NaN (a bucket without rows) equals NaN
    same = lambda u, v: u == v or (math.isnan(u) and math.isnan(v))  # noqa: E731
    return len(a) == len(b) and all(r.keys() == q.keys() and all(same(r[k], q[k]) for k in r) for r, q in zip(a, b))


def test_diagnostics_resume_bit_identically(tmp_path):
    ref = _trainer(3)
    r_ref = ref.fit(progress=False)
    path = str(tmp_path / "ck.pt")
    first = _trainer(3, checkpoint_path=path)
    assert not first.fit(max_steps=7, progress=False)["completed"]  # stops inside the window of steps 7-9
    second = _trainer(3, checkpoint_path=path)
    r2 = second.fit(progress=False)
    assert _rows_equal(r2["diag_history"], r_ref["diag_history"]) and _same(
        second.state_dicts()[0], ref.state_dicts()[0]
    )


def test_a_vanilla_loss_has_no_diagnostics():
    torch.manual_seed(0)
    model = ResMLP(dim=D, cond_dim=DY, width=16, n_blocks=1, cond_hidden=(8, 16))
    schedule = DDPMSchedule(n_steps=K)
    x, y = _data(32, 0)
    t = Trainer(model, schedule, HybridLoss(schedule), TrainData(x, y), train_params(), seed=0, diag_every=1)
    assert t.diag_every == 0 and t.fit(progress=False)["diag_history"] == []
