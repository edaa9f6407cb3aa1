"""The arms of Tables 1 and 2: what produces an arm's candidates (a model, uniform draws, retrieval), one registry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class Arm:
    """One arm: where its candidates come from and how it is drawn and compared.

    Attributes:
        name: the arm's key in params, file names (samples/<split>/<problem>/<name>-<seed>.parquet) and tables.
        label: its name in the report and figures.  color: its matplotlib colour.
        source: "model" (a denoiser trained per seed by the train stage), "uniform" (random guesses), "retrieval"
            (the best training solutions of the nearest training instances, sampler.nearest_samples), "refine"
            (the samples of arm `base`, moved by a sampling-time method, in the sample stage) or "guided" (the model
            arm `base` sampled with violation guidance of its last reverse steps, in the sample stage's pass).
        violation_term: a model arm trained with the constraint-aligned term; its options are params loss.<name>
            (config.ViolationTermParams); an arm without a term trains with the plain diffusion loss and
            loss.<name> = {}.
        x0_term: a model arm trained with the x0-estimate term (diffusion.x0_term, issue 26 item 3: V of the model's
            clean estimate, weighted by w(k)); its options are params loss.<name> (config.X0TermParams). Both flags:
            an arm with both terms, whose loss.<name> is the paper term's options with the x0 term's under `x0`.
        compare_with: the arms this one is compared against (paired bootstraps, Table 2 time intervals).
        base: the arm a "refine" or "guided" arm starts from.
        near_best: a model arm trained only on the solutions within this relative objective gap of their
            instance's best (issue 24 item 4: the prior aimed at the best optimum; generate.load_split); None: on
            every local optimum of the data (the paper).
    """

    name: str
    label: str
    color: str
    source: Literal["model", "uniform", "retrieval", "refine", "guided"]
    violation_term: bool = False
    x0_term: bool = False
    compare_with: tuple[str, ...] = field(default=())
    base: str | None = None
    near_best: float | None = None

    def __post_init__(self):
        if (self.violation_term or self.x0_term) and self.source != "model":
            raise ValueError(f"arm {self.name!r}: a loss term needs source 'model', got {self.source!r}")
        if self.near_best is not None and (self.source != "model" or not self.near_best >= 0):
            raise ValueError(f"arm {self.name!r}: near_best needs source 'model' and a gap >= 0, got {self}")

    @property
    def trained(self) -> bool:
        return self.source == "model"

    @property
    def raw(self) -> bool:
        """Its candidates are drawn by a sample stage of its own (sample.py --method), not moved from another arm's."""
        return self.source in RAW_SOURCES

    @property
    def baseline(self) -> bool:
        """A raw arm without a model: every run has it (present()), in a sample_<name> stage of its own."""
        return self.source in ("uniform", "retrieval")

    @property
    def reads_training_data(self) -> bool:
        """Its candidates are the train split's solutions (data/<problem>/solutions.parquet), not drawn."""
        return self.source == "retrieval"

    @property
    def seeded(self) -> bool:
        """One sample file per model seed (<name>-<seed>.parquet), else one file (<name>.parquet)."""
        return self.trained or (self.source in ("refine", "guided") and self.base in ARMS and ARMS[self.base].seeded)

    @property
    def sampling_time(self) -> bool:
        """Constraint handling at sampling time on top of another arm's samples (refine or guided)."""
        return self.source in ("refine", "guided")


RAW_SOURCES = ("model", "uniform", "retrieval")
ARMS: dict[str, Arm] = {}


def register_arm(arm: Arm) -> Arm:
    """Add an arm to the registry (its position sets its place in every table); returns it."""
    if arm.name in ARMS and ARMS[arm.name] != arm:
        raise ValueError(f"arm {arm.name!r} is already registered as {ARMS[arm.name]}")
    if not arm.name.replace("_", "").replace("+", "").isalnum():
        raise ValueError(f"an arm name is letters, digits, '_' and '+', got {arm.name!r}")
    ARMS[arm.name] = arm
    return arm


def get_arm(name: str) -> Arm:
    if name not in ARMS:
        raise ValueError(f"unknown arm {name!r}; registered: {list(ARMS)}")
    return ARMS[name]


def ordered(names) -> list[str]:
    """Arm names in registry order, unknown names after, sorted."""
    present = set(names)
    return [a for a in ARMS if a in present] + sorted(present - set(ARMS))


def comparisons(names) -> list[tuple[str, str]]:
    """The (a, b) pairs to compare among the present arms, each a against its compare_with, registry order."""
    present = set(names)
    return [(a, b) for a in ordered(present) if a in ARMS for b in ARMS[a].compare_with if b in present]


def refined(base: str) -> Arm:
    """The refine arm of `base` (registered as <base>_proj; derived with a plain label if not registered)."""
    name = f"{base}_proj"
    if name not in ARMS:
        register_arm(Arm(name, f"{label(base)} + proj.", None, "refine", base=base, compare_with=(base,)))
    return ARMS[name]


def guided(base: str) -> Arm:
    """The guided arm of the trained arm `base` (registered as <base>_guided; derived with a plain label if not)."""
    name = f"{base}_guided"
    if name not in ARMS:
        register_arm(Arm(name, f"{label(base)} + guid.", None, "guided", base=base, compare_with=(base,)))
    return ARMS[name]


def baselines() -> list[str]:
    """The registered baseline arms (uniform guesses, retrieval), in registry order."""
    return [a for a, arm in ARMS.items() if arm.baseline]


def present(variants) -> list[str]:
    """The arms a run has: its trained variants, the baselines, the refine arm of each, the guided arm of each
    trained one and the refine arm of each guided one, in registry order."""
    raw = [*variants, *baselines()]
    guided_arms = [guided(a).name for a in variants]
    return ordered(raw + [refined(a).name for a in raw] + guided_arms + [refined(a).name for a in guided_arms])


def root(name: str) -> str:
    """The arm whose candidates this one starts from, following `base` to a raw arm (model, uniform, retrieval)."""
    arm = get_arm(name)
    return root(arm.base) if arm.base else arm.name


def sample_files(names, seeds) -> list[str]:
    """File stems under samples/<split>/<problem>/ of these arms: <arm>-<seed> for seeded arms, else <arm>."""
    return [f"{a}-{s}" for a in ordered(names) if get_arm(a).seeded for s in seeds] + [
        a for a in ordered(names) if not get_arm(a).seeded
    ]


def label(name: str) -> str:
    return ARMS[name].label if name in ARMS else name


def color(name: str) -> str | None:
    return ARMS[name].color if name in ARMS else None


# ---- the registered arms (the paper's three) -------------------------------------------------------
register_arm(
    Arm(
        "constrained",
        "Constr. Diff.",
        "tab:blue",
        "model",
        violation_term=True,
        compare_with=("uniform", "vanilla", "nearest"),
    )
)
register_arm(Arm("vanilla", "Diffusion", "tab:orange", "model", compare_with=("uniform", "nearest")))
register_arm(Arm("uniform", "Uniform", "tab:gray", "uniform"))
# Beyond the paper: the baseline a user tries first (spec 6b), the best training solution of each of the k nearest
# training instances in the normalised condition space (sampler.nearest_samples). Not seeded: no model.
register_arm(Arm("nearest", "Nearest neighbour", "black", "retrieval", compare_with=("uniform",)))
# Beyond the paper (issue 26 item 3): the constraint term on the model's clean estimate x^0 instead of the one-step
# reverse sample. Not in the profiles' variants (training budget): variants=[vanilla,constrained,constrained_x0].
register_arm(
    Arm(
        "constrained_x0",
        "Constr. Diff. (x0 term)",
        "tab:red",
        "model",
        x0_term=True,
        compare_with=("uniform", "vanilla", "constrained"),
    )
)
# Beyond the paper (issue 26 item 5): both terms, the paper's on the one-step reverse sample and the x0 one on the
# clean estimate (loss.constrained_both: the paper's options, x0: the x0 term's), since on val the first carries the
# tabletop's q25 and the second the two-car's. variants=[vanilla,constrained,constrained_both].
register_arm(
    Arm(
        "constrained_both",
        "Constr. Diff. (both terms)",
        "crimson",
        "model",
        violation_term=True,
        x0_term=True,
        compare_with=("uniform", "vanilla", "constrained", "constrained_x0"),
    )
)
# Beyond the paper (issue 24 item 4): the paper's loss on the near-best data only, the solutions within 1 % of
# their instance's best objective (the two-car's data: 30 % of its rows), so that its samples land in the best
# basin more often. Not in the profiles' variants: variants=[vanilla,constrained,constrained_best].
register_arm(
    Arm(
        "constrained_best",
        "Constr. Diff. (near-best data)",
        "darkgoldenrod",
        "model",
        violation_term=True,
        compare_with=("uniform", "constrained", "nearest"),
        near_best=0.01,
    )
)
# Sampling-time constraint handling (terminal projection, trajdiff.online.projection) on each of the three: a 2 x 2
# design (training-time term x sampling-time method) plus the "optimiser alone" baseline uniform_proj.
register_arm(
    Arm(
        "constrained_proj",
        "Constr. Diff. + proj.",
        "tab:cyan",
        "refine",
        base="constrained",
        compare_with=("uniform_proj", "vanilla_proj", "constrained", "nearest_proj"),
    )
)
register_arm(
    Arm(
        "vanilla_proj",
        "Diffusion + proj.",
        "tab:brown",
        "refine",
        base="vanilla",
        compare_with=("uniform_proj", "vanilla", "nearest_proj"),
    )
)
register_arm(Arm("uniform_proj", "Uniform + proj.", "0.35", "refine", base="uniform", compare_with=("uniform",)))
register_arm(
    Arm(
        "nearest_proj",
        "Nearest neighbour + proj.",
        "0.6",
        "refine",
        base="nearest",
        compare_with=("uniform_proj", "nearest"),
    )
)
# Violation guidance inside the reverse process (trajdiff.diffusion.guidance), the other sampling-time method: the
# same 2 x 2 design; it needs a model, so the "optimiser alone" baseline stays uniform_proj.
register_arm(
    Arm(
        "constrained_guided",
        "Constr. Diff. + guid.",
        "tab:purple",
        "guided",
        base="constrained",
        compare_with=("uniform_proj", "vanilla_guided", "constrained", "constrained_proj"),
    )
)
register_arm(
    Arm("vanilla_guided", "Diffusion + guid.", "tab:olive", "guided", base="vanilla", compare_with=("vanilla",))
)
# Both sampling-time methods: the guided samples, then the terminal projection (in the sample stage too).
register_arm(
    Arm(
        "constrained_guided_proj",
        "Constr. Diff. + guid. + proj.",
        "tab:pink",
        "refine",
        base="constrained_guided",
        compare_with=("uniform_proj", "vanilla_guided_proj", "constrained_proj", "constrained_guided"),
    )
)
register_arm(
    Arm(
        "vanilla_guided_proj",
        "Diffusion + guid. + proj.",
        "tab:green",
        "refine",
        base="vanilla_guided",
        compare_with=("vanilla_guided",),
    )
)

# The paper's central comparison: claims (a), (b), (d) and the headline metric.
PRIMARY = ("constrained", "vanilla")
BASELINE = "uniform"
# Beyond the paper (claims e-g): the training-time term with sampling-time projection, against projection alone
# and against projection of the plain model's samples.
REFINED_PRIMARY = ("constrained_proj", "vanilla_proj")
REFINED_BASELINE = "uniform_proj"
