"""Typed, validated params and the profiles (smoke / default / paper) that produce params.yaml."""

from __future__ import annotations

import argparse
import copy
import dataclasses
import difflib
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer, model_validator

from .arms import ARMS, present
from .io import write_bytes_atomic

PROFILES = ("smoke", "default", "paper")
PROJECT_ROOT = Path(__file__).resolve().parents[2]


class ParamsError(ValueError):
    """Bad params: the message names each offending key and what is allowed."""


def keyword_group(cls, group, keywords: dict, *, rename: dict | None = None):
    """The frozen dataclass `cls` of a function's options, from `group` and the old keywords it stands for.

    A function whose long signature a dataclass groups keeps its old keywords working through **keywords; this
    takes the ones that belong to `cls` out of `keywords` (the rest are left for the caller to check).

    Args:
        cls: the dataclass; group: an instance of it, or None (cls of the keywords alone, and its defaults).
        keywords: the caller's keywords, changed in place: the ones taken are removed.
        rename: {old keyword: field} when the old keywords are not the field names (only those are taken then).
    Returns:
        group with the keywords' fields replaced, or cls(**those keywords).
    """
    names = rename or {f.name: f.name for f in dataclasses.fields(cls)}
    taken = {names[k]: keywords.pop(k) for k in list(keywords) if k in names}
    return dataclasses.replace(group, **taken) if group is not None else cls(**taken)


def no_other_keywords(keywords: dict, where: str) -> None:
    """TypeError, as Python's own, for a keyword that none of `where`'s option groups took."""
    if keywords:
        raise TypeError(f"{where}() got an unexpected keyword argument {next(iter(keywords))!r}")


class _Strict(BaseModel):
    """Unknown keys, NaN / inf, and true / false where a number belongs are errors, not silent conversions."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_as_number(cls, value, info):
        if isinstance(value, bool) and cls.model_fields[info.field_name].annotation in (int, float):
            raise ValueError(f"expected a number, got {value!r}")
        return value


PositiveInt = Annotated[int, Field(ge=1)]
ProblemName = Annotated[str, Field(pattern=r"^[A-Za-z_]\w*$")]  # a registered problem (problems.PROBLEMS)


# ---- per-problem sections ----------------------------------------------------------------
class ProblemParams(_Strict):
    n_steps: int = Field(ge=2, le=1000)
    radius_range: tuple[float, float]
    implementation: str | None = Field(
        default=None, pattern=r"^[\w.]+:\w+$", description="'module:Class' of a problem defined outside trajdiff"
    )


class GenerateParams(_Strict):
    n_train: int = Field(ge=1)
    n_val: int = Field(ge=1)
    n_test: int = Field(ge=1)
    starts: int = Field(ge=1, description="random starts per train/val instance")
    test_starts: int = Field(ge=1, description="random starts per test instance (best-known optimum)")
    seed: int = Field(ge=0, description="train seeds seed.., val seed+1e6.., test seed+2e6..")
    dedupe_tol: float = Field(gt=0, description="max |dx| (physical) under which two optima are one")
    max_iter: int = Field(ge=1)
    tie_break: Literal["none", "effort", "smooth"] = Field(
        "none",
        description="second solve per optimum with t_f fixed: least control effort or smoothest controls "
        "among the optima of equal t_f (one solution per homotopy class); none = the min-t_f optimum as found",
    )
    normalisation: Literal["box", "standard"] = Field(
        "box",
        description="how x is normalised for the model: box = the physical box to [-1, 1]; standard = "
        "(x - mean) / std per component, fitted on the train split (the clip box stays the physical box)",
    )


class SampleSizeParams(_Strict):
    n_test_problems: int = Field(ge=1, description="unseen test problems for Table 1 (the first of generate's n_test)")
    n_samples: int = Field(ge=1, description="samples per test problem and model seed")
    n_val_problems: int = Field(ge=1, description="val problems whose raw samples decide recipes (no solves needed)")
    n_val_samples: int = Field(ge=1, description="samples per val problem and model seed")

    def for_split(self, split: str) -> tuple[int, int]:
        """(problems, samples per problem and model seed) of an evaluation split: val or test."""
        if split not in ("val", "test"):
            raise ValueError(f"sample sizes exist for val and test, not {split!r}")
        return (self.n_val_problems, self.n_val_samples) if split == "val" else (self.n_test_problems, self.n_samples)


class WarmstartParams(_Strict):
    n_problems: int = Field(ge=1, description="test problems fed to the solver (Table 2)")
    n_samples: int = Field(ge=1, description="candidates per problem and model seed")
    order_seed: int = Field(ge=0, description="seed of the permutation that interleaves all methods' solves")
    arms: list[str] | None = Field(
        default=None,
        description="the arms whose candidates are solved (Table 2), those of them the run has; None: every arm",
    )
    solvers: dict[str, str] = Field(
        default_factory=dict,
        description="arm -> its solver.settings entry, chosen on val; an arm not named uses 'ipopt'",
    )


class RankRule(_Strict):
    """Draw more candidates than are solved: the `solve` lowest of t_f + penalty * V (after the arm's refinement)
    among `draw` candidates of the instance (online.OnlineRanking)."""

    draw: int = Field(ge=1, description="candidates drawn and refined for the instance")
    solve: int = Field(ge=1, description="of them, the best ones solved")
    penalty: float = Field(ge=0, description="the score's weight of V: t_f + penalty * V")


class TimeToSolutionParams(_Strict):
    """Table 3 (time to solution, spec 6b): test instances one at a time, each arm's k candidates solved at once."""

    n_problems: int = Field(ge=1, description="test problems solved one at a time (the first of the data's test split)")
    k: int = Field(ge=1, description="candidates per instance, drawn for that instance alone (batch = k)")
    order_seed: int = Field(ge=0, description="seed of the per-instance order of the arms' runs")
    arms: list[str] | None = Field(default=None, description="the arms of Table 3 (those the run has); None: every arm")
    sampler: Literal["ddpm", "ddim", "dpmpp2m"] | None = Field(
        default=None, description="the learned arms' sampler in Table 3; None: sampling.sampler"
    )
    steps: int | None = Field(default=None, ge=1, description="its steps (ddim, dpmpp2m); None: sampling.ddim_steps")
    rank: dict[str, RankRule] = Field(
        default_factory=dict, description="arm -> its rank rule, chosen on val (an arm not named solves its k)"
    )
    project: bool = Field(
        default=True,
        description="`trajdiff solve`'s default refinement: the arm <variant>_proj (true) or the raw <variant> (false)",
    )


# ---- shared sections ----------------------------------------------------------------------
class SolverSetting(_Strict):
    """One entry of the warm-start solver menu: a CasADi nlpsol plugin, its options, and the safety net."""

    method: Literal["ipopt", "sqpmethod"]
    options: dict[str, Any] = Field(
        default_factory=dict, description="CasADi nlpsol options over the method's defaults (e.g. ipopt.mu_init)"
    )
    fallback: bool = Field(default=True, description="a failed solve is redone by IPOPT defaults from the same guess")


DEFAULT_SOLVER = "ipopt"  # the setting of an arm that warmstart.<problem>.solvers does not name


class SolverParams(_Strict):
    method: Literal["ipopt", "sqpmethod"] = Field(description="the data generator's solver (generate stage)")
    workers: int = Field(ge=1, le=256)
    settings: dict[str, SolverSetting] = Field(
        default_factory=lambda: {DEFAULT_SOLVER: SolverSetting(method="ipopt", fallback=False)},
        description="the warm-start solver menu by name; warmstart.<problem>.solvers picks one per arm",
    )

    @model_validator(mode="after")
    def _has_the_default(self):
        if DEFAULT_SOLVER not in self.settings:
            raise ValueError(f"solver.settings needs an entry {DEFAULT_SOLVER!r} (the arms not named in solvers)")
        return self


class GTParams(_Strict):
    n_points: int = Field(ge=1)
    n_draws: int = Field(ge=1)
    seed: int = Field(ge=0)


class ModelParams(_Strict):
    denoiser: Literal["unet", "mlp"]
    prediction: Literal["eps", "v"]
    diffusion_steps: int = Field(ge=2, le=10_000)
    base_width: int = Field(ge=4)
    mults: tuple[PositiveInt, ...] = Field(min_length=1, description="U-Net channel multipliers, each >= 1")
    mlp_width: int = Field(ge=8)
    mlp_blocks: int = Field(ge=1)
    cond_hidden: tuple[PositiveInt, PositiveInt] = Field(description="condition MLP widths, each >= 1")
    null_token: Literal["learned", "zeros"]


class _PerProblem(_Strict):
    """A section whose `per_problem` field overrides its other keys for one problem (for_problem)."""

    per_problem: dict[str, dict[str, Any]]

    @model_validator(mode="after")
    def _valid_overrides(self):
        for name, overrides in self.per_problem.items():
            if "per_problem" in overrides:
                raise ValueError(f"per_problem.{name}: cannot nest per_problem")
            try:
                self.for_problem(name)
            except ValidationError as err:
                raise ValueError(
                    "; ".join(f"per_problem.{name}.{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in err.errors())
                ) from None
        return self

    def for_problem(self, name: str):
        """These params with the overrides of problem `name` applied (what that problem's stages use)."""
        return type(self).model_validate({**self.model_dump(exclude={"per_problem"}), **self.per_problem.get(name, {})})


class TrainParams(_PerProblem):
    epochs: int = Field(ge=1)
    batch_size: int = Field(ge=2)
    lr: float = Field(gt=0, lt=1)
    lr_schedule: Literal["constant", "cosine"] = Field(description="after warm-up: constant lr or cosine decay")
    warmup_steps: int = Field(ge=0, description="linear lr warm-up steps")
    lr_min_ratio: float = Field(ge=0, le=1, description="cosine: final lr as a fraction of lr")
    grad_clip: float = Field(gt=0)
    precision: Literal["auto", "fp32", "bf16", "fp16"] = Field(
        description="denoiser under autocast; auto: bf16 only where native and measured faster; fp16 needs CUDA"
    )
    ema_decay: float = Field(ge=0, lt=1)
    p_uncond: float = Field(ge=0, lt=1)
    log_every: int = Field(ge=1, description="steps between logged loss averages")
    val_every: int = Field(ge=1, description="epochs between validation losses")
    checkpoint_every_epochs: int = Field(ge=1, description="epochs between resumable checkpoints")
    # Not part of a dump: a problem's model records the values it was trained with (for_problem), not this map.
    per_problem: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        exclude=True,
        description="overrides of the keys above for one problem, e.g. {twocar: {epochs: 660}}",
    )


class RuntimeParams(_Strict):
    """Where the work runs: torch threads of every stage, the torch device (auto: CUDA when present), and how many
    models the train stage trains at once (each in its own process with threads // train_workers threads)."""

    threads: int = Field(ge=1, le=256)
    device: Literal["auto", "cpu", "cuda"]
    train_workers: int = Field(default=1, ge=1, le=64, description="models trained at once (processes)")


class ViolationTermParams(_Strict):
    """The constraint-aligned term L = L_diff + lam * mean(V / mu_GT) of an arm with violation_term."""

    kind: ClassVar[str] = "violation"  # diffusion.losses.TERM_OPTIONS: the loss's options class (not a field)

    lam: float = Field(ge=0)
    mu_mode: Literal["curve", "per_sample"]
    mu_draws: int = Field(ge=1)
    mu_floor: float = Field(gt=0)
    vio_variance: Literal["beta", "posterior"]
    guided: bool
    guide_scale: float = Field(ge=0)
    guide_rescale: float = Field(ge=0, le=1)
    k_max: int | None = Field(
        None, ge=0, description="the term only on kept rows with 0-based step <= k_max (None: every step, the paper)"
    )

    @model_serializer(mode="wrap")
    def _paper_dump(self, handler):
        """k_max only when set: the paper's term dumps (model files, resume keys) the keys it always had."""
        out = handler(self)
        if out.get("k_max", 0) is None:
            del out["k_max"]
        return out

    @property
    def uses_curve(self) -> bool:
        """Whether the loss reads gt/<problem>/curve.parquet."""
        return self.mu_mode == "curve"


class X0TermParams(_Strict):
    """The x0-estimate term L = L_diff + lam * mean_k(w(k) V(clip(x^0_k)) / s) of an arm with x0_term (issue 26
    item 3, not the paper's; diffusion.x0_term.X0TermOptions). Every key has a default: loss.<arm>: {} is the term
    at these values."""

    kind: ClassVar[str] = "x0"  # diffusion.losses.TERM_OPTIONS: the loss's options class (not a field)

    lam: float = Field(3e-4, ge=0, description="lambda of the term (not on the paper's lambda's scale: x0_term)")
    weight: Literal["alpha_bar", "snr", "none"] = Field(
        "alpha_bar", description="w(k): abar_k, min(SNR_k, snr_max) / snr_max with SNR = abar / (1 - abar), or 1"
    )
    snr_max: float = Field(5.0, gt=0, description="the SNR's cap (weight snr)")
    k_max: int | None = Field(None, ge=0, description="the term only on rows with 0-based step <= k_max (None: all)")
    scale: Literal["mu_gt0", "one"] = Field(
        "mu_gt0", description="s: max(mu_GT(0), mu_floor) of the gt_violation curve, or 1 (raw V)"
    )
    mu_floor: float = Field(1e-3, gt=0, description="floor of s")

    @property
    def uses_curve(self) -> bool:
        """Whether the loss reads gt/<problem>/curve.parquet (scale mu_gt0)."""
        return self.scale == "mu_gt0"


class NoLossOptions(_Strict):
    """loss.<arm> of an arm trained with the plain diffusion loss: {}."""


class ViolationGuidanceParams(_Strict):
    """Gradient guidance by V in the last reverse steps (the *_guided arms; diffusion.guidance.ViolationGuidance)."""

    last_steps: int = Field(ge=0, description="guided final reverse steps k (0: the guided arms equal the raw ones)")
    scale: float = Field(ge=0, le=100, description="each step's move rms, in units of the step's noise std sigma_t")
    max_move: float = Field(gt=0, le=2, description="bound on one component's move in one step (normalised units)")


SAMPLERS = ("ddpm", "ddim", "dpmpp2m")  # the reverse processes of diffusion.sampling.sample


class SamplingParams(_Strict):
    guidance: dict[str, Annotated[float, Field(ge=0)]] = Field(
        min_length=1, description="CFG weight w per problem (paper: 4)"
    )
    violation_guidance: dict[str, ViolationGuidanceParams] = Field(
        default_factory=dict,  # params.yaml must name every problem (Params checks); a bare SamplingParams may not
        description="per problem: the guidance of the *_guided arms (sampled in the same pass)",
    )
    rescale: float = Field(ge=0, le=1)
    sampler: Literal[SAMPLERS]
    ddim_steps: int = Field(ge=1)
    use_ema: bool
    batch_size: int = Field(ge=1)
    seed: int = Field(ge=0)
    precision: Literal["auto", "fp32", "bf16", "fp16"] = Field(
        description="denoiser under autocast; auto: bf16 only where native and measured faster; fp16 needs CUDA"
    )


PROJECTION_PRECISIONS = ("fp64", "fp32")  # the arithmetic of the projection's Adam steps


class ProjectionParams(_PerProblem):
    """Sampling-time terminal projection (the *_proj arms): Adam on V in the normalised box, per sample."""

    steps: int = Field(ge=0, le=100_000, description="Adam steps at most (0: the samples unchanged)")
    lr: float = Field(gt=0, lt=10, description="Adam step size in the normalised space (the box [-1, 1] by default)")
    batch_size: int = Field(ge=1, description="samples optimised together (memory only, not results)")
    precision: Literal[PROJECTION_PRECISIONS] = Field(
        "fp64", description="arithmetic of the Adam steps (x and V of the result are float64 either way)"
    )
    stall_window: int = Field(
        0,
        ge=0,
        le=100_000,
        description="W: a sample whose V is still above stall_ratio x its V W steps before stops "
        "(checked every W steps; 0: only feasibility stops a sample)",
    )
    stall_ratio: float = Field(0.5, gt=0, le=1, description="see stall_window")
    per_problem: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="overrides of the keys above for one problem, e.g. {twocar: {steps: 100}}"
    )

    def options(self) -> dict:
        """The keyword arguments of projection.project() these params set: every key but per_problem."""
        return self.model_dump(exclude={"per_problem"})


class EvaluateParams(_Strict):
    bootstrap: int = Field(ge=10, description="replicates of each paired bootstrap")
    seed: int = Field(ge=0)
    candidates_k: tuple[int, ...] = Field(min_length=1, description="batch sizes k of the k-candidates Table 2 view")

    @model_validator(mode="after")
    def _positive_k(self):
        if any(k < 1 for k in self.candidates_k):
            raise ValueError(f"candidates_k must be >= 1, got {list(self.candidates_k)}")
        return self


class Params(_Strict):
    profile: Literal["smoke", "default", "paper"]
    problems: tuple[ProblemName, ...] = Field(min_length=1)
    variants: tuple[str, ...] = Field(min_length=1, description="the trained arms (arms.ARMS with source 'model')")
    seeds: tuple[int, ...] = Field(min_length=1)
    runtime: RuntimeParams
    problem: dict[ProblemName, ProblemParams]
    generate: dict[ProblemName, GenerateParams]
    solver: SolverParams
    gt_violation: GTParams
    model: ModelParams
    train: TrainParams
    loss: dict[str, Any] = Field(
        description="per trained arm: ViolationTermParams, X0TermParams, or {} (NoLossOptions), as its Arm says"
    )
    sampling: SamplingParams
    projection: ProjectionParams
    sample_sizes: dict[ProblemName, SampleSizeParams]
    evaluate: EvaluateParams
    warmstart: dict[ProblemName, WarmstartParams]
    time_to_solution: dict[ProblemName, TimeToSolutionParams] = Field(default_factory=dict)

    @field_validator("loss", mode="after")
    @classmethod
    def _typed_loss_options(cls, loss: dict) -> dict:
        """Each arm's loss options as the class its registration asks for (the violation term's, the x0 term's, or
        none: Arm.violation_term, Arm.x0_term)."""
        out, problems = {}, []
        for arm, opts in loss.items():
            if arm not in ARMS or not ARMS[arm].trained:
                problems.append(f"loss.{arm}: not a registered trained arm ({[a for a in ARMS if ARMS[a].trained]})")
                continue
            term = ARMS[arm].violation_term, ARMS[arm].x0_term
            kind = ViolationTermParams if term[0] else X0TermParams if term[1] else NoLossOptions
            try:
                out[arm] = kind.model_validate(opts if opts is not None else {})
            except ValidationError as err:
                problems += [
                    f"loss.{arm}.{'.'.join(map(str, e['loc']))}: {e['msg']}"
                    + (f" (got {e['input']!r})" if e["type"] not in ("missing", "extra_forbidden") else "")
                    for e in err.errors()
                ]
        if problems:
            raise ValueError("; ".join(problems))
        return out

    def loss_term(self, variant: str) -> ViolationTermParams | X0TermParams | None:
        """The constraint-term options of a trained arm (the paper's or the x0 term's), None for the plain loss."""
        opts = self.loss[variant]
        return None if isinstance(opts, NoLossOptions) else opts

    @model_validator(mode="after")
    def _every_problem_configured(self):
        """The cross-section rules, in this order (the first broken one is the error)."""
        self._unique_lists()
        self._known_problem_names()
        self._registered_variants()
        self._every_section_names_the_problems()
        self._guidance_fits_the_sampler()
        present(self.variants)  # registers the derived arms of this run's variants
        self._warmstart_fits_the_sizes()
        for p, tts in self.time_to_solution.items():
            unknown = [a for a in tts.arms or [] if a not in ARMS]
            if unknown:
                raise ValueError(f"time_to_solution.{p}.arms: {unknown} are not registered arms ({list(ARMS)})")
            for arm, rule in tts.rank.items():
                if arm not in ARMS:
                    raise ValueError(f"time_to_solution.{p}.rank: {arm!r} is not a registered arm ({list(ARMS)})")
                if rule.solve > rule.draw:
                    raise ValueError(f"time_to_solution.{p}.rank.{arm}: solve={rule.solve} exceeds draw={rule.draw}")
            if (tts.sampler or self.sampling.sampler) != "ddpm":
                guided = [a for a in tts.arms or present(self.variants) if _guided(a)]
                if guided:
                    raise ValueError(f"time_to_solution.{p}: the guided arms {guided} need the ddpm sampler")
        return self

    def _unique_lists(self) -> None:
        for key in ("problems", "variants", "seeds"):
            values = list(getattr(self, key))
            if len(set(values)) != len(values):
                raise ValueError(f"{key} must be unique, got {values}")
        if any(s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be >= 0, got {list(self.seeds)}")
        if self.sampling.ddim_steps > self.model.diffusion_steps:
            raise ValueError(
                f"sampling.ddim_steps={self.sampling.ddim_steps} exceeds model.diffusion_steps="
                f"{self.model.diffusion_steps}"
            )

    def _known_problem_names(self) -> None:
        known = set(self.problems) | set(self.problem)  # a profile may configure problems it does not run
        for key, names in (
            ("sampling.guidance", self.sampling.guidance),
            ("sampling.violation_guidance", self.sampling.violation_guidance),
            ("train.per_problem", self.train.per_problem),
            ("projection.per_problem", self.projection.per_problem),
        ):
            unknown = sorted(set(names) - known)
            if unknown:
                raise ValueError(f"{key} has unknown problems {unknown} (configured: {sorted(known)})")

    def _registered_variants(self) -> None:
        trainable = [a for a, arm in ARMS.items() if arm.trained]
        for v in self.variants:
            if v not in trainable:
                raise ValueError(f"variants: {v!r} is not a registered trained arm; registered: {trainable}")
            if v not in self.loss:
                raise ValueError(f"loss.{v} is missing (its loss options; {{}} for the plain diffusion loss)")

    def _every_section_names_the_problems(self) -> None:
        for section in ("problem", "generate", "sample_sizes", "warmstart"):
            missing = [p for p in self.problems if p not in getattr(self, section)]
            if missing:
                have = sorted(getattr(self, section))
                raise ValueError(f"section '{section}' lacks entries for problems {missing} (it has {have})")
        for key, names in (
            ("sampling.guidance", self.sampling.guidance),
            ("sampling.violation_guidance", self.sampling.violation_guidance),
        ):
            missing = [p for p in self.problems if p not in names]
            if missing:
                raise ValueError(f"{key} lacks an entry for problems {missing}")

    def _guidance_fits_the_sampler(self) -> None:
        for p, g in self.sampling.violation_guidance.items():
            if g.last_steps > self.model.diffusion_steps:
                raise ValueError(
                    f"sampling.violation_guidance.{p}.last_steps={g.last_steps} exceeds model.diffusion_steps="
                    f"{self.model.diffusion_steps}"
                )
            if g.last_steps and self.sampling.sampler != "ddpm":
                raise ValueError(f"sampling.violation_guidance.{p} needs sampling.sampler: ddpm (the guided arms)")

    def _warmstart_fits_the_sizes(self) -> None:
        for p in self.problems:
            unknown = [a for a in self.warmstart[p].arms or [] if a not in ARMS]
            if unknown:
                raise ValueError(f"warmstart.{p}.arms: {unknown} are not registered arms ({list(ARMS)})")
            for arm, name in self.warmstart[p].solvers.items():
                if arm not in ARMS:
                    raise ValueError(f"warmstart.{p}.solvers: {arm!r} is not a registered arm ({list(ARMS)})")
                if name not in self.solver.settings:
                    menu = list(self.solver.settings)
                    raise ValueError(f"warmstart.{p}.solvers.{arm}: {name!r} is not in solver.settings ({menu})")
        for p in self.problems:
            if self.sample_sizes[p].n_test_problems > self.generate[p].n_test:
                raise ValueError(
                    f"sample_sizes.{p}.n_test_problems={self.sample_sizes[p].n_test_problems} "
                    f"exceeds generate.{p}.n_test"
                )
            if self.warmstart[p].n_problems > self.sample_sizes[p].n_test_problems:
                raise ValueError(f"warmstart.{p}.n_problems exceeds sample_sizes.{p}.n_test_problems")
            if self.warmstart[p].n_samples > self.sample_sizes[p].n_samples:
                raise ValueError(f"warmstart.{p}.n_samples exceeds sample_sizes.{p}.n_samples")


def _guided(name: str) -> bool:
    """The arm, or an arm it starts from, samples with violation guidance (the ddpm sampler only)."""
    while name:
        if ARMS[name].source == "guided":
            return True
        name = ARMS[name].base
    return False


def _format_error(err: ValidationError, model: type[BaseModel]) -> str:
    lines, errors = [], err.errors()
    closest = {}  # loc of an unknown key -> loc of the allowed key it is closest to (a likely typo)
    for e in errors:
        if e["type"] == "extra_forbidden":
            close = difflib.get_close_matches(str(e["loc"][-1]), _allowed_keys(model, e["loc"][:-1]), n=1)
            if close:
                closest[tuple(e["loc"])] = (*e["loc"][:-1], close[0])
    typos = set(closest.values()) & {tuple(e["loc"]) for e in errors if e["type"] == "missing"}
    for e in errors:
        key = ".".join(str(part) for part in e["loc"]) or "<root>"
        msg = e["msg"]
        if tuple(e["loc"]) in typos:  # missing, and misspelt next to it: the unknown key's line says both
            continue
        if e["type"] == "extra_forbidden":
            near = closest.get(tuple(e["loc"]))
            hint = f" (did you mean {near[-1]!r}{', which is missing' if near in typos else ''}?)" if near else ""
            msg = f"unknown key{hint}; allowed here: {_allowed_keys(model, e['loc'][:-1])}"
        elif "input" in e and e["type"] != "missing" and not isinstance(e["input"], dict):  # not a whole section
            msg += "" if f"got {e['input']!r}" in msg else f" (got {e['input']!r})"  # our validators name it
        lines.append(f"  {msg}" if key == "<root>" else f"  {key}: {msg}")  # a cross-section rule names its keys
    return "invalid params:\n" + "\n".join(lines)


def _allowed_keys(model: type[BaseModel], loc) -> list[str]:
    for part in loc:
        if isinstance(part, str) and part in getattr(model, "model_fields", {}):
            ann = model.model_fields[part].annotation
            args = getattr(ann, "__args__", ())
            model = args[-1] if args and isinstance(args[-1], type) and issubclass(args[-1], BaseModel) else ann
    return sorted(getattr(model, "model_fields", {}))


def validate(raw: dict) -> Params:
    """Validate a params mapping, raising ParamsError that names each bad key."""
    try:
        return Params.model_validate(raw)
    except ValidationError as err:
        raise ParamsError(_format_error(err, Params)) from None


def load_params(path: str | Path = "params.yaml") -> Params:
    """Load and validate params.yaml (relative to the working directory, as DVC runs stages)."""
    path = Path(path)
    if not path.exists():
        raise ParamsError(f"params file not found: {path}")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark, problem = getattr(err, "problem_mark", None), getattr(err, "problem", None)
        if mark is not None and problem:  # the place and the problem, not the parser's whole story
            raise ParamsError(f"not valid YAML at line {mark.line + 1}, column {mark.column + 1}: {problem}") from None
        raise ParamsError(f"not valid YAML: {' '.join(str(err).split())}") from None
    return validate(raw or {})


# ---- profiles -------------------------------------------------------------------------------
def _deep_merge(base: dict, override: dict, prefix: str = "") -> dict:
    out = copy.deepcopy(base)
    for key, val in (override or {}).items():
        if key not in out:
            raise ParamsError(f"profile override has unknown key {prefix}{key}; allowed: {sorted(out)}")
        out[key] = (
            _deep_merge(out[key], val, f"{prefix}{key}.")
            if isinstance(val, dict) and isinstance(out[key], dict)
            else val
        )
    return out


def render_profile(name: str, profiles_dir: Path = PROJECT_ROOT / "profiles") -> dict:
    """profiles/default.yaml, with profiles/<name>.yaml merged over it (validated)."""
    if name not in PROFILES:
        raise ParamsError(f"unknown profile {name!r}; allowed: {list(PROFILES)}")
    raw = yaml.safe_load((profiles_dir / "default.yaml").read_text())
    if name != "default":
        raw = _deep_merge(raw, yaml.safe_load((profiles_dir / f"{name}.yaml").read_text()))
    raw["profile"] = name
    validate(raw)
    return raw


def write_profile(name: str, out: Path = PROJECT_ROOT / "params.yaml") -> Path:
    """Write the rendered profile to params.yaml, which DVC tracks value by value."""
    raw = render_profile(name)
    header = (
        f"# Rendered from profiles/ by `python -m trajdiff.config use {name}`; sweep with dvc exp run -S key=value.\n"
    )
    return write_bytes_atomic(
        (header + yaml.safe_dump(raw, sort_keys=False, default_flow_style=None, width=100)).encode(), out
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m trajdiff.config", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    use = sub.add_parser("use", help="render a profile into params.yaml")
    use.add_argument("profile", choices=PROFILES)
    sub.add_parser("check", help="validate params.yaml")
    args = ap.parse_args(argv)
    import logging

    from .logs import setup_logging

    setup_logging()
    log = logging.getLogger(__name__)
    try:
        if args.cmd == "use":
            log.info("wrote %s (profile %s)", write_profile(args.profile), args.profile)
        else:
            log.info("params.yaml OK (profile %s)", load_params().profile)
    except ParamsError as err:
        raise SystemExit(str(err)) from None


if __name__ == "__main__":
    main()
