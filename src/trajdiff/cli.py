"""Command line: `trajdiff solve` (online warm-started solving) and `trajdiff profile` (render params)."""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from trajdiff.infra.config import PROFILES, PROJECTION_PRECISIONS, SAMPLERS, ParamsError, write_profile

logger = logging.getLogger(__name__)


def _bounded(kind, minimum, *, inclusive: bool = True):
    """An argparse type: a finite `kind` (int or float) >= minimum (> minimum when not inclusive)."""
    op = ">=" if inclusive else ">"
    what = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} {op} {minimum}, got {text!r}") from None
        ok = value >= minimum if inclusive else value > minimum
        if not (ok and math.isfinite(value)):
            finite_what = what if kind is int else "a finite number"
            raise argparse.ArgumentTypeError(f"expected {finite_what} {op} {minimum}, got {text}")
        return value

    return parse


_positive_int = _bounded(int, 1)
_nonnegative_int = _bounded(int, 0)
_positive_float = _bounded(float, 0, inclusive=False)
_weight = _bounded(float, 0)


UNIFORM = "uniform"  # --model value: uniform random guesses instead of a model


def available_memory() -> int | None:
    """Bytes of memory this process can still take (Linux MemAvailable, else free physical pages), or None."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def request_bytes(n_samples: int, x_dim: int, width: int) -> int:
    """A lower bound of the memory `trajdiff solve` takes for n_samples candidates sampled in one batch.

    Per candidate: the denoiser's rows (two with classifier-free guidance), each with a few float32 activations
    of the network's width and a few x-sized float32 states, and the float64 candidates, their projection and
    the solver's solutions (a few x-sized copies).
    """
    return n_samples * (2 * (3 * width + 4 * x_dim) * 4 + 3 * x_dim * 8)


def _model_width(path: Path) -> int:
    """The denoiser width of a train-stage model file (its config), 0 when it cannot be read here (the load that
    follows names the problem)."""
    try:
        from trajdiff.diffusion.checkpoint import load_checkpoint

        return int(load_checkpoint(path, mmap=True)["config"]["model"]["mlp_width"])
    except Exception:
        return 0


def check_request(n_samples: int, x_dim: int, model: Path | None) -> str | None:
    """Why the request cannot fit this machine's free memory (a one-line message with both sizes), or None."""
    need, free = request_bytes(n_samples, x_dim, _model_width(model) if model else 0), available_memory()
    if free is None or need <= free:
        return None
    gib = 2**30
    return (
        f"--samples {n_samples}: needs at least {need / gib:.1f} GiB of memory (candidates of {x_dim} numbers, "
        f"sampled in one batch), more than the {free / gib:.1f} GiB free here; ask for fewer samples"
    )


@dataclass(frozen=True)
class Recipe:
    """What `trajdiff solve` runs when an option is not given: Table 3's arm for this request (arm_recipe)."""

    arm: str  # the arm whose recipe it is (constrained_proj, uniform_proj, ...), or "" without params for the problem
    samples: int
    workers: int
    guidance: float
    sampler: str
    ddim_steps: int
    project_steps: int
    project_lr: float
    project_precision: str
    solver: str  # a solver.settings entry
    max_iter: int


def _params_for(path: str | None):
    """The params whose val-chosen recipe is the default: --params, else ./params.yaml, else the default profile."""
    from trajdiff.infra.config import load_params, render_profile, validate

    if path:
        return load_params(path)
    return load_params("params.yaml") if Path("params.yaml").exists() else validate(render_profile("default"))


def recipe_for(params, problem, variant: str, *, project: bool | None = None) -> Recipe:
    """The defaults of a request: the arm `variant` (a model's, or "uniform") with the projection or without it
    (None: time_to_solution.<problem>.project, the refinement chosen on val).

    A problem params do not configure gets the command's plain defaults (16 candidates, 1 process, DDPM, w = 4,
    no projection, IPOPT's defaults).
    """
    from trajdiff.arms import ARMS, PRIMARY, refined
    from trajdiff.evaluation.time_to_solution import arm_recipe

    name = problem.name
    if name not in params.problems:
        return Recipe("", 16, 1, 4.0, "ddpm", 50, 0, 0.03, "fp64", "ipopt", 500)
    tts = params.time_to_solution.get(name)
    project = (tts.project if tts else True) if project is None else project
    arm = f"{variant}_proj" if project and f"{variant}_proj" in ARMS else variant
    arm = arm if arm in ARMS else (refined(PRIMARY[0]).name if project else PRIMARY[0])  # the paper's method
    sampling, projection = arm_recipe(params, name, arm)  # a raw arm's projection has steps 0, the params' lr
    wp = params.warmstart.get(name)
    return Recipe(
        arm=arm,
        samples=tts.k if tts else 16,
        workers=params.solver.workers,
        guidance=sampling.guidance,
        sampler=sampling.sampler,
        ddim_steps=sampling.ddim_steps,
        project_steps=projection.steps,
        project_lr=projection.lr,
        project_precision=projection.precision,
        solver=(wp.solvers.get(arm, "ipopt") if wp else "ipopt"),
        max_iter=params.generate[name].max_iter,
    )


def _model_variant(path: Path) -> str:
    """The arm a train-stage model file was trained as (its config's variant; the paper's method, arms.PRIMARY[0],
    when unreadable)."""
    from trajdiff.arms import PRIMARY

    try:
        from trajdiff.diffusion.checkpoint import load_checkpoint

        return str(load_checkpoint(path, mmap=True)["config"].get("variant") or PRIMARY[0])
    except Exception:
        return PRIMARY[0]


def _resolve_model(args) -> Path | None:
    """--model as a local file (downloaded for an MLflow URI), None for uniform guesses; raises FileNotFoundError."""
    from trajdiff.infra.tracking import download_model, download_registered_weights

    if not args.model or args.model == UNIFORM:
        return None
    model = Path(args.model)
    if args.model.startswith("runs:/"):
        model = download_model(args.model, Path(tempfile.mkdtemp(prefix="trajdiff-model-")))
    elif args.model.startswith("models:/"):  # the registry: only its weights-only .pt file is loaded
        model = download_registered_weights(args.model, Path(tempfile.mkdtemp(prefix="trajdiff-model-")))
    if not model.exists():
        raise FileNotFoundError(f"model file not found: {model}")
    return model


def _fill(args, recipe: Recipe) -> None:
    """Every option the user did not give (None) takes the recipe's value."""
    for key in ("samples", "workers", "guidance", "sampler", "ddim_steps", "project_steps", "project_lr",
                "project_precision", "solver"):  # fmt: skip
        if getattr(args, key) is None:
            setattr(args, key, getattr(recipe, key))


def _solve(args) -> int:
    from trajdiff.online.instance import make_params, plot_result

    try:
        from trajdiff.problems import get_problem

        problem = get_problem(args.problem, implementation=args.implementation)
        p = make_params(problem, goal=args.goal, obstacles=args.obstacle or [])
        params = _params_for(args.params)
    except (ValueError, ParamsError) as err:
        logger.error("%s", err)
        return 2
    from trajdiff.infra.tracking import TrackingError

    try:
        model = _resolve_model(args)
        project = None if args.project_steps is None else args.project_steps > 0  # None: the recipe's choice
        recipe = recipe_for(params, problem, _model_variant(model) if model else UNIFORM, project=project)
        _fill(args, recipe)
        if refused := check_request(args.samples, problem.x_dim, model):
            logger.error("%s", refused)
            return 2
        if args.guide_steps > 0 and (model is None or args.sampler != "ddpm"):
            logger.error(
                "--guide-steps needs a model (--model) and the ddpm sampler; got --model %s --sampler %s",
                args.model,
                args.sampler,
            )
            return 2
        if args.solver not in params.solver.settings:
            logger.error("--solver %s: not in solver.settings (%s)", args.solver, ", ".join(params.solver.settings))
            return 2
        result = _run(args, problem, p, params, model, recipe)
    except (ValueError, TrackingError, FileNotFoundError) as err:  # a bad model file or URI (named), bad options
        logger.error("%s", err)
        return 2
    except (MemoryError, RuntimeError) as err:  # an allocation the estimate let through
        if not isinstance(err, MemoryError) and "alloc" not in str(err).lower():
            raise
        logger.error("--samples %d: out of memory (%s); ask for fewer samples", args.samples, str(err)[:120])
        return 2
    print(result.table())  # the command's result, on stdout
    if args.png:
        logger.info("wrote %s", plot_result(problem, p, result, Path(args.png)))
    return 0 if result.optima else 1


def _run(args, problem, p, params, model: Path | None, recipe: Recipe):
    """Load the model and start the solver processes (before the clock), then solve_online: Table 3's path."""
    import time

    from trajdiff.evaluation.warmstart import menu_specs
    from trajdiff.online.instance import LoadedModel, solve_online
    from trajdiff.solving.pool import SolverPool

    t0 = time.perf_counter()
    loaded = LoadedModel.load(model, problem) if model is not None else None
    load_s = time.perf_counter() - t0
    spec = menu_specs(problem, params.solver, [args.solver], max_iter=recipe.max_iter)[args.solver]
    t1 = time.perf_counter()
    with SolverPool([spec], workers=args.workers) as pool:
        pool_s = time.perf_counter() - t1
        what = f"the recipe of {recipe.arm} (params)" if recipe.arm else "no recipe in params for this problem"
        sampler = f"{args.sampler} {args.ddim_steps} steps" if args.sampler != "ddpm" else "ddpm"
        logger.info(
            "%s: %d candidates, %s, w %g, projection %d steps, solver %s on %d process(es); model loaded in %.3f s, "
            "solvers ready in %.3f s (both before the clock)",
            what, args.samples, sampler if model else "uniform guesses", args.guidance, args.project_steps,
            args.solver, args.workers, load_s, pool_s,
        )  # fmt: skip
        return solve_online(
            problem,
            p,
            model_path=loaded,
            n_samples=args.samples,
            pool=pool,
            solver=spec,
            guidance=args.guidance,
            sampler=args.sampler,
            ddim_steps=args.ddim_steps,
            seed=args.seed,
            precision=args.precision,
            project_steps=args.project_steps,
            project_lr=args.project_lr,
            project_precision=args.project_precision,
            guide={"last_steps": args.guide_steps, "scale": args.guide_scale, "max_move": args.guide_max_move}
            if args.guide_steps
            else None,
        )


def _instance_options(s: argparse.ArgumentParser) -> None:
    """`trajdiff solve`'s instance and model: the problem, its parameters, the model, the params of the recipe."""
    s.add_argument("--problem", required=True, help="a registered problem (built in: tabletop, twocar)")
    s.add_argument("--implementation", metavar="MODULE:CLASS", help="the Problem class of a problem of your own")
    s.add_argument("--goal", nargs=2, type=float, metavar=("X", "Y"), help="tabletop goal corner")
    s.add_argument(
        "--obstacle",
        nargs=3,
        type=float,
        action="append",
        metavar=("X", "Y", "R"),
        help="an obstacle disc; repeat for each (tabletop 4, twocar 2)",
    )
    s.add_argument(
        "--model",
        default=UNIFORM,
        help="train-stage model file, an MLflow runs:/ or models:/<name>@<alias> URI, or 'uniform'",
    )
    s.add_argument(
        "--params",
        metavar="PATH",
        help="the params whose val-chosen recipe fills every option not given (default: ./params.yaml, else the "
        "default profile); the recipe is Table 3's arm: the model's variant (or uniform), + _proj where "
        "time_to_solution.<problem>.project",
    )


def _recipe_options(s: argparse.ArgumentParser) -> None:
    """`trajdiff solve`'s recipe: candidates, sampler, solver, projection and guidance (unset: the params' own)."""
    s.add_argument("--samples", type=_positive_int, help="candidates to sample and solve (>= 1; recipe: its k)")
    s.add_argument(
        "--workers", type=_positive_int, help="solver processes (1 = in this process; recipe: solver.workers)"
    )
    s.add_argument("--guidance", type=_weight, help="CFG weight w (>= 0; the paper: 4; recipe: sampling.guidance)")
    s.add_argument(
        "--sampler", choices=list(SAMPLERS), help="reverse process (dpmpp2m: DPM-Solver++(2M); recipe: Table 3's)"
    )
    s.add_argument("--ddim-steps", type=_positive_int, help="steps of ddim and dpmpp2m (>= 1; recipe: Table 3's)")
    s.add_argument("--solver", metavar="NAME", help="a solver.settings entry (recipe: warmstart.<problem>.solvers)")
    s.add_argument("--seed", type=int, default=0, help="seed of the sampling generator")
    s.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="denoiser under autocast")
    s.add_argument(
        "--project-steps",
        type=_nonnegative_int,
        metavar="M",
        help="terminal projection of the candidates before the solves: Adam steps on V at most "
        "(0 = none; recipe: projection.steps of the problem)",
    )
    s.add_argument("--project-lr", type=_positive_float, help="projection Adam step size (> 0; recipe: projection.lr)")
    s.add_argument(
        "--project-precision", choices=PROJECTION_PRECISIONS, help="projection arithmetic (recipe: projection's)"
    )
    s.add_argument(
        "--guide-steps",
        type=_nonnegative_int,
        default=0,
        metavar="K",
        help="violation guidance in the last K reverse steps (ddpm; 0 = none; trajdiff.diffusion.guidance)",
    )
    s.add_argument(
        "--guide-scale", type=_positive_float, default=1.0, help="guidance move rms per step, in units of sigma_t"
    )
    s.add_argument(
        "--guide-max-move", type=_positive_float, default=0.05, help="guidance move bound per component and step"
    )


def parser() -> argparse.ArgumentParser:
    """The command line: `trajdiff solve ...` and `trajdiff profile <name>`."""
    ap = argparse.ArgumentParser(prog="trajdiff", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("solve", help="sample candidates from a model and warm-start the solver from them")
    _instance_options(s)
    _recipe_options(s)
    s.add_argument("--png", default="solve.png", help="where to draw the solutions ('' for none)")
    pr = sub.add_parser("profile", help="render a profile into params.yaml")
    pr.add_argument("name", choices=PROFILES)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    from trajdiff.infra.logs import setup_logging

    setup_logging()
    if args.cmd == "profile":
        try:
            logger.info("wrote %s", write_profile(args.name))
        except ParamsError as err:
            logger.error("%s", err)
            return 2
        return 0
    return _solve(args)


if __name__ == "__main__":
    sys.exit(main())
