"""Params: profiles render and validate; bad params stop with the key named."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from trajdiff.infra.config import PROFILES, ParamsError, load_params, render_profile, validate

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", PROFILES)
def test_every_profile_renders_and_validates(name):
    raw = render_profile(name)
    params = validate(raw)
    assert params.profile == name
    assert set(params.problems) == {"tabletop", "twocar"}
    assert len(params.seeds) == 3


def test_committed_params_yaml_is_a_rendered_profile():
    raw = yaml.safe_load((ROOT / "params.yaml").read_text())
    assert raw == render_profile(raw["profile"])


def test_paper_profile_has_the_papers_sizes():
    p = validate(render_profile("paper"))
    assert (p.model.denoiser, p.model.prediction, p.model.base_width, p.model.mults) == ("unet", "eps", 128, (4, 4, 8))
    assert (p.train.epochs, p.train.batch_size, p.train.lr, p.loss["constrained"].lam) == (200, 512, 8e-5, 0.1)
    assert p.sample_sizes["tabletop"].n_test_problems == 200 and p.sample_sizes["twocar"].n_test_problems == 500
    assert p.gt_violation.n_points == 128 and p.gt_violation.n_draws == 100


@pytest.mark.parametrize(
    "path, value, needle",
    [
        (("train", "lrr"), 1.0, "train.lrr: unknown key (did you mean 'lr'?); allowed here: ['batch_size'"),
        (
            ("loss", "constrained", "mu_mode"),
            "mean",
            "loss.constrained.mu_mode: Input should be 'curve' or 'per_sample'",
        ),
        (("loss", "vanilla", "lam"), 0.1, "loss.vanilla"),
        (("train", "lr"), "fast", "train.lr: Input should be a valid number"),
        (("train", "lr"), -1.0, "train.lr: Input should be greater than 0"),
        (("model", "prediction"), "x0", "model.prediction: Input should be 'eps' or 'v'"),
        (("generate", "twocar", "n_test"), 0, "generate.twocar.n_test"),
        (("solver", "method"), "snopt", "solver.method: Input should be 'ipopt' or 'sqpmethod'"),
    ],
)
def test_bad_params_name_the_key_and_what_is_allowed(path, value, needle):
    raw = render_profile("smoke")
    node = raw
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert needle in str(err.value)


def test_cross_section_rules_are_checked():
    raw = render_profile("smoke")
    raw["sample_sizes"]["tabletop"]["n_test_problems"] = 10_000
    with pytest.raises(
        ParamsError, match="sample_sizes.tabletop.n_test_problems=10000 exceeds generate.tabletop.n_test"
    ):
        validate(raw)
    raw = render_profile("smoke")
    raw["sample_sizes"]["tabletop"]["n_val_problems"] = 10_000  # val instances are drawn, not solved: no bound
    validate(raw)


@pytest.mark.parametrize(
    "key, value, needle",
    [
        ("seeds", [0, 0, 1], "seeds must be unique, got [0, 0, 1]"),
        ("seeds", [-1, 2], "seeds must be >= 0"),
        ("problems", ["tabletop", "tabletop"], "problems must be unique"),
    ],
)
def test_seeds_and_problems_are_unique(key, value, needle):
    """Duplicated seeds would count a model twice in Table 1 (DVC's matrix would collapse them)."""
    raw = render_profile("smoke")
    raw[key] = value
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert needle in str(err.value)


def test_unknown_profile_and_missing_file(tmp_path):
    with pytest.raises(ParamsError, match="unknown profile 'huge'"):
        render_profile("huge")
    with pytest.raises(ParamsError, match="params file not found"):
        load_params(tmp_path / "nope.yaml")


@pytest.mark.parametrize(
    "guidance, needle",
    [
        ({"tabletop": 4.0}, "sampling.guidance lacks an entry for problems ['twocar']"),
        ({"tabletop": 4.0, "twocar": 1.0, "tablettop": 2.0}, "unknown problems ['tablettop']"),
        ({"tabletop": 4.0, "twocar": float("inf")}, "sampling.guidance.twocar: Input should be a finite number"),
        ({"tabletop": -1.0, "twocar": 1.0}, "sampling.guidance.tabletop: Input should be greater than or equal to 0"),
    ],
)
def test_guidance_is_one_finite_weight_per_problem(guidance, needle):
    raw = render_profile("smoke")
    raw["sampling"]["guidance"] = guidance
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert needle in str(err.value)


G = {"last_steps": 20, "scale": 0.5, "max_move": 0.05}


@pytest.mark.parametrize(
    "vg, sampler, needle",
    [
        ({"tabletop": G}, "ddpm", "sampling.violation_guidance lacks an entry for problems ['twocar']"),
        ({"tabletop": G, "twocar": G, "car": G}, "ddpm", "sampling.violation_guidance has unknown problems ['car']"),
        ({"tabletop": G, "twocar": {**G, "last_steps": 501}}, "ddpm", "twocar.last_steps=501 exceeds model.diff"),
        ({"tabletop": G, "twocar": {**G, "max_move": 0}}, "ddpm", "twocar.max_move: Input should be greater than 0"),
        ({"tabletop": G, "twocar": {**G, "scale": float("nan")}}, "ddpm", "twocar.scale: Input should be a finite"),
        ({"tabletop": G, "twocar": {**G, "last_steps": True}}, "ddpm", "last_steps: Value error, expected a number"),
        ({"tabletop": G, "twocar": G}, "ddim", "sampling.violation_guidance.tabletop needs sampling.sampler: ddpm"),
    ],
)
def test_violation_guidance_per_problem_is_validated(vg, sampler, needle):
    raw = render_profile("smoke")
    raw["sampling"]["violation_guidance"], raw["sampling"]["sampler"] = vg, sampler
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert needle in str(err.value)


@pytest.mark.parametrize(
    "path, value, needle",
    [
        (("model", "cond_hidden"), [0, 64], "model.cond_hidden.0: Input should be greater than or equal to 1"),
        (("model", "mults"), [0, 2], "model.mults.0: Input should be greater than or equal to 1"),
        (("sampling", "ddim_steps"), 600, "sampling.ddim_steps=600 exceeds model.diffusion_steps=500"),
        (("train", "epochs"), True, "train.epochs: Value error, expected a number, got True"),
        (
            ("generate", "tabletop", "dedupe_tol"),
            float("inf"),
            "generate.tabletop.dedupe_tol: Input should be a finite number",
        ),
        (("loss", "constrained", "lam"), float("inf"), "loss.constrained.lam: Input should be a finite number"),
        (("loss", "constrained", "lam"), float("nan"), "loss.constrained.lam: Input should be a finite number"),
    ],
)
def test_values_that_used_to_pass_silently_are_errors(path, value, needle):
    test_bad_params_name_the_key_and_what_is_allowed(path, value, needle)


def test_a_message_that_names_the_bad_value_does_not_repeat_it():
    raw = render_profile("smoke")
    raw["train"]["epochs"] = True
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert str(err.value).count("got True") == 1, str(err.value)


def test_an_unknown_key_gets_the_closest_allowed_one():
    raw = render_profile("smoke")
    raw["sampleing"] = raw.pop("sampling")
    with pytest.raises(ParamsError) as err:
        validate(raw)
    lines = str(err.value).splitlines()
    assert lines[1].startswith("  sampleing: unknown key (did you mean 'sampling', which is missing?); allowed here")
    assert len(lines) == 2  # no separate "sampling: Field required"


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda r: r.update(variants=["vanilla", "ablation"]), "variants: 'ablation' is not a registered trained arm"),
        (lambda r: r.update(variants=["uniform"]), "variants: 'uniform' is not a registered trained arm"),
        (lambda r: r["loss"].pop("constrained"), "loss.constrained is missing"),
        (lambda r: r["loss"].update(vanilla={"lam": 0.1}), "loss.vanilla.lam: Extra inputs are not permitted"),
        (lambda r: r["loss"].update(ablation={}), "loss.ablation: not a registered trained arm"),
        (lambda r: r["runtime"].update(device="tpu"), "runtime.device: Input should be 'auto', 'cpu' or 'cuda'"),
        (lambda r: r["projection"].update(steps=-1), "projection.steps: Input should be greater than or equal to 0"),
        (lambda r: r["projection"].update(precision="fp16"), "projection.precision: Input should be 'fp64' or 'fp32'"),
        (lambda r: r["projection"].update(stall_ratio=0), "projection.stall_ratio: Input should be greater than 0"),
        (lambda r: r["problem"]["tabletop"].update(implementation="not a path"), "problem.tabletop.implementation"),
    ],
)
def test_arm_and_runtime_sections_are_checked(edit, needle):
    raw = render_profile("smoke")
    edit(raw)
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert needle in str(err.value)


@pytest.mark.parametrize(
    "per_problem, needle",
    [
        ({"twocar": {"epochs": 0}}, "per_problem.twocar.epochs: Input should be greater than or equal to 1"),
        ({"twocar": {"epoch": 600}}, "per_problem.twocar.epoch: Extra inputs are not permitted"),
        ({"cars": {"epochs": 600}}, "train.per_problem has unknown problems ['cars']"),
        ({"twocar": {"per_problem": {}}}, "per_problem.twocar: cannot nest per_problem"),
    ],
)
def test_per_problem_train_overrides_are_checked(per_problem, needle):
    test_arm_and_runtime_sections_are_checked(lambda r: r["train"].update(per_problem=per_problem), needle)


def test_per_problem_train_overrides_apply_to_their_problem_only():
    raw = render_profile("smoke")
    raw["train"]["per_problem"] = {"twocar": {"epochs": 7, "batch_size": 16}}
    train = validate(raw).train
    assert (train.for_problem("twocar").epochs, train.for_problem("twocar").batch_size) == (7, 16)
    assert train.for_problem("tabletop").model_dump() == train.model_dump()  # no overrides: the same params
    assert "per_problem" not in train.for_problem("twocar").model_dump()  # models record resolved values only


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda r: r.update(seeds=[0, 0, 1]), "  Value error, seeds must be unique, got [0, 0, 1]"),
        (lambda r: r.update(problems=["tabeltop"]), "section 'problem' lacks entries for problems ['tabeltop'] (it"),
        (lambda r: r["evaluate"].update(candidates_k=[0, 5]), "  evaluate: Value error, candidates_k must be >= 1"),
    ],
)
def test_a_cross_section_error_is_short_and_does_not_dump_the_params(edit, needle):
    """A rule checked on a whole section (or all params) names its keys; the section itself is not echoed back."""
    raw = render_profile("smoke")
    edit(raw)
    with pytest.raises(ParamsError) as err:
        validate(raw)
    assert needle in str(err.value)
    assert "<root>" not in str(err.value) and "(got {" not in str(err.value) and len(str(err.value)) < 200


def test_a_params_file_that_is_not_yaml_is_named(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("seeds: [0, 1\nproblems: tabletop\n")
    with pytest.raises(ParamsError, match="^not valid YAML at line 2, column 9: expected ',' or ']', but got ':'$"):
        load_params(path)


def test_projection_per_problem_overrides_one_problem_and_is_checked():
    raw = render_profile("smoke")
    raw["projection"]["per_problem"] = {"twocar": {"steps": 100}}
    params = validate(raw)
    assert params.projection.for_problem("twocar").steps == 100
    assert params.projection.for_problem("tabletop").steps == raw["projection"]["steps"]
    assert params.projection.for_problem("twocar").lr == raw["projection"]["lr"]
    for bad, needle in (
        ({"twocar": {"steps": -1}}, "per_problem.twocar.steps: Input should be greater than or equal to 0"),
        ({"twocar": {"stepz": 1}}, "per_problem.twocar.stepz: Extra inputs are not permitted"),
        ({"tablettop": {"steps": 1}}, "projection.per_problem has unknown problems ['tablettop']"),
    ):
        raw["projection"]["per_problem"] = bad
        with pytest.raises(ParamsError) as err:
            validate(raw)
        assert needle in str(err.value), str(err.value)


def test_keyword_group_takes_its_old_keywords_and_leaves_the_rest():
    import dataclasses

    from trajdiff.infra.config import keyword_group, no_other_keywords

    @dataclasses.dataclass(frozen=True)
    class Opts:
        a: int = 1
        b: str = "x"

    kw = {"a": 2, "other": 3}
    assert keyword_group(Opts, None, kw) == Opts(a=2) and kw == {"other": 3}
    assert keyword_group(Opts, Opts(b="y"), {"a": 5}) == Opts(5, "y")
    kw = {"old_b": "z", "b": "w"}  # with rename only the old names are taken
    assert keyword_group(Opts, None, kw, rename={"old_b": "b"}) == Opts(b="z") and kw == {"b": "w"}
    with pytest.raises(TypeError, match=r"f\(\) got an unexpected keyword argument 'b'"):
        no_other_keywords(kw, "f")
    no_other_keywords({}, "f")
