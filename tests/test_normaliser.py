"""The box and standard normalisers: fit on train only, round trips, exact +-1 box bounds, and the clip box."""

import json
import shutil

import numpy as np
import pandas as pd
import pytest
import torch

from trajdiff.dataset.generate import STD_FLOOR, load_split, normalisation_from
from trajdiff.dataset.gt_violation import violation_curve
from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.sampling import sample
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.config import GenerateParams
from trajdiff.modeling.models import split_tensors
from trajdiff.modeling.sampler import uniform_samples
from trajdiff.online.projection import project
from trajdiff.problems import Normaliser, get_problem

OLD_KEYS = ["x_lo", "x_hi", "y_lo", "y_hi"]


def _in_box(norm, x, rtol=1e-6):
    """x [M, D] physical lies in [box_lo, box_hi] up to rtol of the box width."""
    tol = rtol * (norm.box_hi - norm.box_lo)
    return bool(((x >= norm.box_lo - tol) & (x <= norm.box_hi + tol)).all())


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_box_normaliser_unit_bounds_are_exactly_pm1(name, small_data):
    norm = normalisation_from(get_problem(name), small_data[name])
    assert norm.is_box
    z_lo, z_hi = norm.unit_bounds()
    assert (z_lo == -1.0).all() and (z_hi == 1.0).all()
    for dtype in (torch.float32, torch.float64):
        t_lo, t_hi = norm.unit_bounds(torch.zeros((), dtype=dtype))
        assert t_lo.dtype == dtype and (t_lo == -1.0).all() and (t_hi == 1.0).all()
    # the arithmetic behind it, on arbitrary widths: 2 (hi - lo) / (hi - lo) - 1 == 1, 2 (lo - lo) / w - 1 == -1
    rng = np.random.default_rng(0)
    lo, hi = rng.uniform(-10, 10, 1000), rng.uniform(-10, 10, 1000) + 20.0
    arb = Normaliser(lo, hi, np.zeros(1), np.ones(1))
    assert (arb.unit_bounds()[0] == -1.0).all() and (arb.unit_bounds()[1] == 1.0).all()
    assert (arb.unit_bounds(torch.zeros((), dtype=torch.float32))[1] == 1.0).all()


def test_to_dict_of_the_box_normaliser_has_exactly_the_old_keys_and_old_dicts_load(small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])
    d = norm.to_dict()
    assert list(d) == OLD_KEYS
    assert d == {k: getattr(norm, k).tolist() for k in OLD_KEYS}  # what the old to_dict wrote
    old = json.loads(json.dumps(d))  # an existing normalisation.json / model file's "normaliser"
    back = Normaliser.from_dict(old)
    assert back.is_box and np.array_equal(back.box_lo, back.x_lo) and np.array_equal(back.box_hi, back.x_hi)
    assert json.dumps(back.to_dict()) == json.dumps(old)  # bit-identical bytes when written again
    # an explicit box equal to the x bounds is still the box normaliser, with the old keys
    same = Normaliser(norm.x_lo, norm.x_hi, norm.y_lo, norm.y_hi, box_lo=norm.x_lo.copy(), box_hi=norm.x_hi.copy())
    assert list(same.to_dict()) == OLD_KEYS


def test_standard_normaliser_round_trips_and_serialises_its_box(small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"], kind="standard")
    box = normalisation_from(problem, small_data["tabletop"])
    assert not norm.is_box
    np.testing.assert_array_equal(norm.box_lo, box.x_lo)
    np.testing.assert_array_equal(norm.box_hi, box.x_hi)
    x, _, _ = load_split(problem, small_data["tabletop"], "val")
    z = norm.x_to_unit(x)
    np.testing.assert_allclose(norm.x_from_unit(z), x, rtol=0, atol=1e-12)
    zt = norm.x_to_unit(torch.as_tensor(x))
    np.testing.assert_allclose(norm.x_from_unit(zt).numpy(), x, rtol=0, atol=1e-12)
    d = norm.to_dict()
    assert list(d) == OLD_KEYS + ["box_lo", "box_hi"]
    again = Normaliser.from_dict(json.loads(json.dumps(d)))
    assert json.dumps(again.to_dict()) == json.dumps(d)
    np.testing.assert_array_equal(again.unit_bounds()[0], norm.unit_bounds()[0])
    # the clip box is the image of the physical box (around the mean, not +-1: a component near a bound may give <1)
    z_lo, z_hi = norm.unit_bounds()
    np.testing.assert_allclose(norm.x_from_unit(z_lo), box.x_lo, atol=1e-12)
    np.testing.assert_allclose(norm.x_from_unit(z_hi), box.x_hi, atol=1e-12)
    assert (z_lo < 0).all() and (z_hi > 0).all() and (z_lo < -1).any() and (z_hi > 1).any()


@pytest.mark.parametrize("name", ["tabletop", "twocar"])
def test_standard_mean_and_std_are_numpys_on_the_train_split(name, small_data):
    problem = get_problem(name)
    norm = normalisation_from(problem, small_data[name], kind="standard")
    x, _, _ = load_split(problem, small_data[name], "train")
    width = norm.box_hi - norm.box_lo
    np.testing.assert_allclose((norm.x_lo + norm.x_hi) / 2, np.mean(x, 0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        (norm.x_hi - norm.x_lo) / 2, np.maximum(np.std(x, 0), STD_FLOOR * width), rtol=1e-12, atol=1e-12
    )
    z = norm.x_to_unit(x)  # standardised train solutions: mean 0, std 1 where the floor does not bind
    free = np.std(x, 0) > STD_FLOOR * width
    assert free.any()
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(z[:, free].std(0), 1, rtol=1e-9)
    assert np.isfinite(z).all()


def _edit_solution(src, dst, split):
    """A copy of a data dir with the first solution of `split` moved (controls scaled by 0.5, t_f + 0.3)."""
    shutil.copytree(src, dst)
    probs = pd.read_parquet(dst / "problems.parquet")
    sols = pd.read_parquet(dst / "solutions.parquet")
    ids = set(probs.problem_id[probs.split == split])
    i = int(np.flatnonzero(sols.problem_id.isin(ids))[0])
    x = np.asarray(sols.x.iloc[i], float).copy()
    x[1:] *= 0.5
    x[0] += 0.3
    sols.at[sols.index[i], "x"] = x
    sols.to_parquet(dst / "solutions.parquet")
    return dst


@pytest.mark.parametrize("kind", ["standard", "box"])
def test_normaliser_is_fitted_on_the_train_split_only(kind, small_data, tmp_path):
    problem, src = get_problem("tabletop"), small_data["tabletop"]
    ref = normalisation_from(problem, src, kind=kind).to_dict()
    for split in ("val", "test"):
        moved = _edit_solution(src, tmp_path / split, split)
        assert normalisation_from(problem, moved, kind=kind).to_dict() == ref, split
    moved = _edit_solution(src, tmp_path / "train", "train")
    if kind == "standard":  # the box only moves with the train minimum of t_f; the standard one with every value
        assert normalisation_from(problem, moved, kind=kind).to_dict() != ref


def test_unknown_kind_is_refused_and_the_param_defaults_to_box(small_data):
    with pytest.raises(ValueError, match="normalisation"):
        normalisation_from(get_problem("tabletop"), small_data["tabletop"], kind="minmax")
    base = dict(n_train=1, n_val=1, n_test=1, starts=1, test_starts=1, seed=0, dedupe_tol=1e-3, max_iter=10)
    assert GenerateParams(**base).normalisation == "box"
    assert GenerateParams(**base, normalisation="standard").normalisation == "standard"
    with pytest.raises(ValueError, match="normalisation"):
        GenerateParams(**base, normalisation="minmax")


def test_uniform_samples_box_bits_unchanged_and_standard_fills_the_physical_box(small_data):
    problem = get_problem("tabletop")
    box = normalisation_from(problem, small_data["tabletop"])
    got = uniform_samples(problem, box, 5, 40, torch.Generator().manual_seed(3))
    z = torch.rand(200, problem.x_dim, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 2 - 1
    assert np.array_equal(got, box.x_from_unit(z).numpy())  # today's expression, bit for bit
    std = normalisation_from(problem, small_data["tabletop"], kind="standard")
    x = uniform_samples(problem, std, 5, 40, torch.Generator().manual_seed(3))
    assert _in_box(std, x)
    span = (x.max(0) - x.min(0)) / (std.box_hi - std.box_lo)
    assert span.min() > 0.8  # uniform over the physical box, not over mean -+ std


@pytest.fixture(scope="module")
def tabletop_net():
    problem = get_problem("tabletop")
    torch.manual_seed(0)
    net = ResMLP(dim=problem.x_dim, cond_dim=problem.cond_dim, width=16, n_blocks=1, cond_hidden=(8, 16)).eval()
    return problem, net


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_standard_model_samples_never_leave_the_physical_box(sampler, small_data, tabletop_net):
    problem, net = tabletop_net
    norm = normalisation_from(problem, small_data["tabletop"], kind="standard")
    sch = DDPMSchedule(n_steps=20)
    _, p, _ = load_split(problem, small_data["tabletop"], "train")
    y = torch.as_tensor(norm.y_to_unit(problem.condition_features(p)), dtype=torch.float32).repeat(8, 1)
    clip = norm.unit_bounds(y)
    z = sample(
        net, sch, y, generator=torch.Generator().manual_seed(0), x_dim=problem.x_dim, sampler=sampler, ddim_steps=5
    )
    zc = sample(
        net,
        sch,
        y,
        generator=torch.Generator().manual_seed(0),
        x_dim=problem.x_dim,
        sampler=sampler,
        ddim_steps=5,
        clip=clip,
    )
    assert (zc >= clip[0]).all() and (zc <= clip[1]).all()
    assert (zc.abs() > 1).any()  # the box is not +-1 here: the default clip would have cut these
    assert _in_box(norm, norm.x_from_unit(zc.double()).numpy())
    # the default +-1 clip is mean -+ std here, which leaves the physical box where a mean sits near a bound
    assert z.abs().max() <= 1 and not _in_box(norm, norm.x_from_unit(z.double()).numpy())


def test_pm1_clip_tensors_are_the_default_bit_for_bit(small_data, tabletop_net):
    problem, net = tabletop_net
    box = normalisation_from(problem, small_data["tabletop"])
    sch = DDPMSchedule(n_steps=20)
    x0, y = split_tensors(problem, box, small_data["tabletop"], "train")
    clip = box.unit_bounds(x0)
    for kw in (dict(), dict(sampler="ddim", ddim_steps=5), dict(clip_x0=False)):
        a = sample(net, sch, y, generator=torch.Generator().manual_seed(1), x_dim=problem.x_dim, **kw)
        b = sample(net, sch, y, generator=torch.Generator().manual_seed(1), x_dim=problem.x_dim, clip=clip, **kw)
        assert torch.equal(a, b), kw
    vio = problem.model_violation(box)
    for term in (dict(mu_mode="per_sample", mu_draws=2), dict(mu_mode="per_sample", mu_draws=2, guided=True)):
        plain = HybridLoss(sch, violation_fn=vio, **term)
        clipped = HybridLoss(sch, violation_fn=vio, clip=clip, **term)
        la = plain(net, x0, y, generator=torch.Generator().manual_seed(2))
        lb = clipped(net, x0, y, generator=torch.Generator().manual_seed(2))
        assert all(torch.equal(la[k], lb[k]) for k in la), term


def test_standard_split_tensors_loss_and_projection_respect_the_box(small_data, tabletop_net):
    problem, net = tabletop_net
    norm = normalisation_from(problem, small_data["tabletop"], kind="standard")
    x0, y = split_tensors(problem, norm, small_data["tabletop"], "train")
    z_lo, z_hi = norm.unit_bounds(x0)
    assert (x0 >= z_lo).all() and (x0 <= z_hi).all() and (x0.abs() > 1).any()  # not clipped to +-1
    seen = []
    vio = problem.model_violation(norm)

    def recording(z, yy):
        seen.append(z.detach())
        return vio(z, yy)

    loss = HybridLoss(DDPMSchedule(n_steps=20), violation_fn=recording, clip=(z_lo, z_hi), mu_mode="per_sample")
    out = loss(net, x0, y, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out["loss"]) and seen
    assert all(((s >= z_lo) & (s <= z_hi)).all() for s in seen)
    # projection from guesses far outside the box comes back inside it
    _, p, _ = load_split(problem, small_data["tabletop"], "train")
    rng = np.random.default_rng(0)
    guesses = norm.x_from_unit(rng.uniform(-8, 8, size=(len(p), problem.x_dim)))
    res = project(problem, norm, guesses, p, steps=5, lr=0.05)
    assert _in_box(norm, res.x, rtol=1e-12)


@pytest.mark.parametrize("kind", ["box", "standard"])
def test_gt_violation_curve_evaluates_v_inside_the_physical_box(kind, small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"], kind=kind)
    x, p, _ = load_split(problem, small_data["tabletop"], "train")
    seen, terms = [], problem.violation_terms

    def recording(xx, pp):
        seen.append(xx.numpy().copy())
        return terms(xx, pp)

    problem.violation_terms = recording  # this instance only (get_problem builds a fresh one)
    curve = violation_curve(
        problem,
        norm,
        DDPMSchedule(n_steps=20),
        x[:3],
        p[:3],
        n_draws=4,
        generator=torch.Generator().manual_seed(0),
        progress=False,
    )
    assert len(curve) == 20 and np.isfinite(curve["mean"]).all()
    allx = np.concatenate(seen)
    assert _in_box(norm, allx)
    # late steps are mostly noise: points sit on the box's faces, the physical box, not mean -+ std
    assert np.isclose(allx, norm.box_hi, rtol=0, atol=1e-9).any()


def test_a_bad_normalisation_file_is_refused_naming_it(small_data, tmp_path):
    from trajdiff.infra.io import DataError
    from trajdiff.modeling.models import load_normaliser

    problem = get_problem("tabletop")
    good = normalisation_from(problem, small_data["tabletop"]).to_dict()
    (tmp_path / "normalisation.json").write_text(json.dumps(good))
    assert load_normaliser(tmp_path, problem).to_dict() == good
    y = problem.cond_dim
    dims = f"x / condition bounds of shapes [(1,)] / [({y},)], expected ({problem.x_dim},) / ({y},) (tabletop"
    for content, needle in [
        ("{", "normalisation.json: not valid JSON"),
        (json.dumps({"x_lo": good["x_lo"]}), "normalisation.json: lacks keys ['x_hi', 'y_lo', 'y_hi']"),
        (json.dumps({**good, "x_lo": [0.0], "x_hi": [1.0]}), dims),
        (json.dumps({**good, "x_hi": good["x_lo"]}), "normalisation.json: every bound must be finite, with lo < hi"),
    ]:
        (tmp_path / "normalisation.json").write_text(content)
        with pytest.raises(DataError) as err:
            load_normaliser(tmp_path, problem)
        assert needle in str(err.value)
    with pytest.raises(DataError, match="normalisation.json not found"):
        load_normaliser(tmp_path / "nothing", problem)


def test_train_solutions_outside_the_box_or_none_at_all_are_refused(small_data, tmp_path):
    """split_tensors no longer clips train solutions silently: one far outside the box is named by problem_id."""
    from trajdiff.infra.io import DataError

    problem, src, bad = get_problem("tabletop"), small_data["tabletop"], tmp_path / "bad"
    shutil.copytree(src, bad)
    norm = normalisation_from(problem, src)
    split_tensors(problem, norm, src, "train")  # the generated data passes
    sols, probs = pd.read_parquet(src / "solutions.parquet"), pd.read_parquet(src / "problems.parquet")
    train = sols.problem_id.isin(probs.problem_id[probs.split == "train"])
    row = sols.index[train][1]
    x = np.array(sols.at[row, "x"])
    x[3] = 3.0  # a control of 3 in a box of [-1, 1]
    sols.at[row, "x"] = x.tolist()
    sols.to_parquet(bad / "solutions.parquet")
    pid = sols.problem_id[row]
    with pytest.raises(DataError, match=rf"train solution of problem_id {pid} lies outside .* component 3 \(x = 3,"):
        split_tensors(problem, norm, bad, "train")
    sols[~train].to_parquet(bad / "solutions.parquet")
    with pytest.raises(DataError, match="bad/solutions.parquet: no train solutions"):
        split_tensors(problem, norm, bad, "train")
