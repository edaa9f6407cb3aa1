"""Typed, validated params and the profiles (smoke / default / paper) that produce params.yaml."""

from __future__ import annotations

import argparse
import copy
import dataclasses
import difflib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from trajdiff.arms import ARMS, present
from trajdiff.infra.io import write_bytes_atomic
from trajdiff.infra.schema import (
    DEFAULT_SOLVER,
    PROJECTION_PRECISIONS,
    SAMPLERS,
    EvaluateParams,
    GenerateParams,
    GTParams,
    ModelParams,
    NoLossOptions,
    PositiveInt,
    ProblemName,
    ProblemParams,
    ProjectionParams,
    RankRule,
    RuntimeParams,
    SampleSizeParams,
    SamplingParams,
    SolverParams,
    SolverSetting,
    StrictSection,
    TimeToSolutionParams,
    TrainParams,
    ViolationGuidanceParams,
    ViolationTermParams,
    WarmstartParams,
    X0TermParams,
)

__all__ = [  # this module's API and the sections (schema), importable from here
    "PROFILES",
    "PACKAGE_ROOT",
    "project_root",
    "ParamsError",
    "keyword_group",
    "no_other_keywords",
    "Params",
    "validate",
    "load_params",
    "render_profile",
    "write_profile",
    "DEFAULT_SOLVER",
    "PROJECTION_PRECISIONS",
    "SAMPLERS",
    "EvaluateParams",
    "GenerateParams",
    "GTParams",
    "ModelParams",
    "NoLossOptions",
    "PositiveInt",
    "ProblemName",
    "ProblemParams",
    "ProjectionParams",
    "RankRule",
    "RuntimeParams",
    "SampleSizeParams",
    "SamplingParams",
    "SolverParams",
    "SolverSetting",
    "TimeToSolutionParams",
    "TrainParams",
    "ViolationGuidanceParams",
    "ViolationTermParams",
    "WarmstartParams",
    "X0TermParams",
]

PROFILES = ("smoke", "default", "paper")
PACKAGE_ROOT = Path(__file__).resolve().parents[3]  # the checkout the library was installed from


def project_root(start: Path | None = None) -> Path:
    """The DVC project this process works in: the nearest directory from `start` (the working directory) up that
    holds a dvc.yaml, else the library's own checkout. A stage runs in its project's root (DVC's working directory),
    so a copy of the project uses its own params, profiles and MLflow store even where its interpreter imports the
    library from the original (an editable install copied with the project's .venv)."""
    here = Path(start or Path.cwd()).resolve()
    return next((d for d in (here, *here.parents) if (d / "dvc.yaml").is_file()), PACKAGE_ROOT)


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


class Params(StrictSection):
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
        none: Arm.violation_term, Arm.x0_term; both: the paper's with x0 set)."""
        out, problems = {}, []
        for arm, opts in loss.items():
            if arm not in ARMS or not ARMS[arm].trained:
                problems.append(f"loss.{arm}: not a registered trained arm ({[a for a in ARMS if ARMS[a].trained]})")
                continue
            term = ARMS[arm].violation_term, ARMS[arm].x0_term
            kind = ViolationTermParams if term[0] else X0TermParams if term[1] else NoLossOptions
            try:
                out[arm] = kind.model_validate(opts if opts is not None else {})
                if kind is ViolationTermParams and (out[arm].x0 is not None) != term[1]:
                    problems.append(
                        f"loss.{arm}.x0: arm {arm!r} has both terms: give x0 (x0: {{}} for its defaults)"
                        if term[1]
                        else f"loss.{arm}.x0: arm {arm!r} is registered without the x0 term (arms.Arm.x0_term)"
                    )
            except ValidationError as err:
                problems += [
                    f"loss.{arm}.{'.'.join(map(str, e['loc']))}: {e['msg']}"
                    + (f" (got {e['input']!r})" if e["type"] not in ("missing", "extra_forbidden") else "")
                    for e in err.errors()
                ]
        if problems:
            raise ValueError("; ".join(problems))
        return out

    def loss_term(self, variant: str, problem: str | None = None) -> ViolationTermParams | X0TermParams | None:
        """The constraint-term options of a trained arm (the paper's or the x0 term's), None for the plain loss; with
        `problem`, its per_problem overrides applied (what that problem's model trains with)."""
        opts = self.loss[variant]
        if isinstance(opts, NoLossOptions):
            return None
        return opts.for_problem(problem) if problem is not None else opts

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
            *((f"loss.{v}.per_problem", getattr(self.loss.get(v), "per_problem", {})) for v in self.variants),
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


def render_profile(name: str, profiles_dir: Path | None = None) -> dict:
    """profiles/default.yaml, with profiles/<name>.yaml merged over it (validated); profiles_dir: the project's."""
    profiles_dir = profiles_dir or project_root() / "profiles"
    if name not in PROFILES:
        raise ParamsError(f"unknown profile {name!r}; allowed: {list(PROFILES)}")
    raw = yaml.safe_load((profiles_dir / "default.yaml").read_text())
    if name != "default":
        raw = _deep_merge(raw, yaml.safe_load((profiles_dir / f"{name}.yaml").read_text()))
    raw["profile"] = name
    validate(raw)
    return raw


def write_profile(name: str, out: Path | None = None) -> Path:
    """Write the rendered profile to the project's params.yaml (or `out`), which DVC tracks value by value."""
    out = out or project_root() / "params.yaml"
    raw = render_profile(name)
    header = (
        f"# Rendered from profiles/ by `python -m trajdiff.infra.config use {name}`;"
        " sweep with dvc exp run -S key=value.\n"
    )
    return write_bytes_atomic(
        (header + yaml.safe_dump(raw, sort_keys=False, default_flow_style=None, width=100)).encode(), out
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m trajdiff.infra.config", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    use = sub.add_parser("use", help="render a profile into params.yaml")
    use.add_argument("profile", choices=PROFILES)
    sub.add_parser("check", help="validate params.yaml")
    args = ap.parse_args(argv)
    import logging

    from trajdiff.infra.logs import setup_logging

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
