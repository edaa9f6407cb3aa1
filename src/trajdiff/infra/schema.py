"""The typed sections of params.yaml: one strict pydantic model per section (config.Params holds them)."""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer, model_validator

PROJECTION_PRECISIONS = ("fp64", "fp32")  # the arithmetic of the projection's Adam steps


class StrictSection(BaseModel):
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
class ProblemParams(StrictSection):
    n_steps: int = Field(ge=2, le=1000)
    radius_range: tuple[float, float]
    implementation: str | None = Field(
        default=None, pattern=r"^[\w.]+:\w+$", description="'module:Class' of a problem defined outside trajdiff"
    )


class GenerateParams(StrictSection):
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


class SampleSizeParams(StrictSection):
    n_test_problems: int = Field(ge=1, description="unseen test problems for Table 1 (the first of generate's n_test)")
    n_samples: int = Field(ge=1, description="samples per test problem and model seed")
    n_val_problems: int = Field(ge=1, description="val problems whose raw samples decide recipes (no solves needed)")
    n_val_samples: int = Field(ge=1, description="samples per val problem and model seed")

    def for_split(self, split: str) -> tuple[int, int]:
        """(problems, samples per problem and model seed) of an evaluation split: val or test."""
        if split not in ("val", "test"):
            raise ValueError(f"sample sizes exist for val and test, not {split!r}")
        return (self.n_val_problems, self.n_val_samples) if split == "val" else (self.n_test_problems, self.n_samples)


class WarmstartParams(StrictSection):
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


class RankRule(StrictSection):
    """Draw more candidates than are solved: the `solve` lowest of t_f + penalty * V (after the arm's refinement)
    among `draw` candidates of the instance (online.OnlineRanking)."""

    draw: int = Field(ge=1, description="candidates drawn and refined for the instance")
    solve: int = Field(ge=1, description="of them, the best ones solved")
    penalty: float = Field(ge=0, description="the score's weight of V: t_f + penalty * V")


class TimeToSolutionParams(StrictSection):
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
    project_precision: Literal[PROJECTION_PRECISIONS] = Field(
        "fp64",
        description="the per-instance projection's arithmetic (the *_proj arms' steps and lr are projection's): fp64 "
        "runs in CasADi, row by row, faster at a batch of k than torch's fp32 (projection.project, engine casadi)",
    )


# ---- shared sections ----------------------------------------------------------------------
class SolverSetting(StrictSection):
    """One entry of the warm-start solver menu: a CasADi nlpsol plugin, its options, and the safety net."""

    method: Literal["ipopt", "sqpmethod"]
    options: dict[str, Any] = Field(
        default_factory=dict, description="CasADi nlpsol options over the method's defaults (e.g. ipopt.mu_init)"
    )
    fallback: bool = Field(default=True, description="a failed solve is redone by IPOPT defaults from the same guess")


DEFAULT_SOLVER = "ipopt"  # the setting of an arm that warmstart.<problem>.solvers does not name


class SolverParams(StrictSection):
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


class GTParams(StrictSection):
    n_points: int = Field(ge=1)
    n_draws: int = Field(ge=1)
    seed: int = Field(ge=0)


class ModelParams(StrictSection):
    denoiser: Literal["unet", "mlp"]
    prediction: Literal["eps", "v"]
    diffusion_steps: int = Field(ge=2, le=10_000)
    base_width: int = Field(ge=4)
    mults: tuple[PositiveInt, ...] = Field(min_length=1, description="U-Net channel multipliers, each >= 1")
    mlp_width: int = Field(ge=8)
    mlp_blocks: int = Field(ge=1)
    cond_hidden: tuple[PositiveInt, PositiveInt] = Field(description="condition MLP widths, each >= 1")
    null_token: Literal["learned", "zeros"]


class _PerProblem(StrictSection):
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


class RuntimeParams(StrictSection):
    """Where the work runs: torch threads of every stage, the torch device (auto: CUDA when present), and how many
    models the train stage trains at once, each in its own process with model_threads torch threads (they set the
    model's numerics, so a model's bytes do not depend on how many train beside it, nor on the machine's cores)."""

    threads: int = Field(ge=1, le=256)
    device: Literal["auto", "cpu", "cuda"]
    train_workers: int | Literal["auto"] = Field(
        default="auto", description="models trained at once (processes); auto: the cores // model_threads"
    )
    model_threads: int = Field(default=1, ge=1, le=256, description="torch threads of each model of the train stage")

    @field_validator("train_workers")
    @classmethod
    def _workers(cls, v):
        if v != "auto" and not 1 <= v <= 64:
            raise ValueError(f"train_workers must be auto or 1..64, got {v}")
        return v


class X0TermParams(_PerProblem):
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
    per_problem: dict[str, dict[str, Any]] = Field(
        default_factory=dict, exclude=True, description="overrides of the keys above for one problem"
    )

    @property
    def uses_curve(self) -> bool:
        """Whether the loss reads gt/<problem>/curve.parquet (scale mu_gt0)."""
        return self.scale == "mu_gt0"


class ViolationTermParams(_PerProblem):
    """The constraint-aligned term L = L_diff + lam * mean(V / mu_GT) of an arm with violation_term, plus (with
    x0) the x0-estimate term beside it (beyond the paper: an arm with both terms, issue 26 item 5)."""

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
    x0: X0TermParams | None = Field(None, description="the x0-estimate term added beside this one (None: the paper)")
    # Not part of a dump: a problem's model records the values it was trained with (for_problem), not this map.
    per_problem: dict[str, dict[str, Any]] = Field(
        default_factory=dict, exclude=True, description="overrides of the keys above for one problem"
    )

    @model_validator(mode="after")
    def _per_problem_on_the_arm(self):
        if self.x0 is not None and self.x0.per_problem:
            raise ValueError("x0.per_problem: give a problem's x0 options as per_problem.<problem>.x0 of the arm")
        return self

    @model_serializer(mode="wrap")
    def _paper_dump(self, handler):
        """k_max and x0 only when set: the paper's term dumps (model files, resume keys) the keys it always had."""
        out = handler(self)
        for key in ("k_max", "x0"):
            if key in out and out[key] is None:
                del out[key]
        return out

    @property
    def uses_curve(self) -> bool:
        """Whether the loss reads gt/<problem>/curve.parquet (either term)."""
        return self.mu_mode == "curve" or (self.x0 is not None and self.x0.uses_curve)


class NoLossOptions(StrictSection):
    """loss.<arm> of an arm trained with the plain diffusion loss: {}."""


class ViolationGuidanceParams(StrictSection):
    """Gradient guidance by V in the last reverse steps (the *_guided arms; diffusion.guidance.ViolationGuidance)."""

    last_steps: int = Field(ge=0, description="guided final reverse steps k (0: the guided arms equal the raw ones)")
    scale: float = Field(ge=0, le=100, description="each step's move rms, in units of the step's noise std sigma_t")
    max_move: float = Field(gt=0, le=2, description="bound on one component's move in one step (normalised units)")


SAMPLERS = ("ddpm", "ddim", "dpmpp2m")  # the reverse processes of diffusion.sampling.sample


class SamplingParams(StrictSection):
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


class EvaluateParams(StrictSection):
    bootstrap: int = Field(ge=10, description="replicates of each paired bootstrap")
    seed: int = Field(ge=0)
    candidates_k: tuple[int, ...] = Field(min_length=1, description="batch sizes k of the k-candidates Table 2 view")

    @model_validator(mode="after")
    def _positive_k(self):
        if any(k < 1 for k in self.candidates_k):
            raise ValueError(f"candidates_k must be >= 1, got {list(self.candidates_k)}")
        return self
