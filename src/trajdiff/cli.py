"""Command line: `trajdiff solve` (online warm-started solving) and `trajdiff profile` (render params)."""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import tempfile
from pathlib import Path

from .config import PROFILES, PROJECTION_PRECISIONS, SAMPLERS, ParamsError, write_profile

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
        from .diffusion.checkpoint import load_checkpoint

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


def _solve(args) -> int:
    from .online import make_params, plot_result, solve_online
    from .problems import get_problem

    try:
        problem = get_problem(args.problem, implementation=args.implementation)
        p = make_params(problem, goal=args.goal, obstacles=args.obstacle or [])
    except ValueError as err:
        logger.error("%s", err)
        return 2
    from .tracking import TrackingError, download_model, download_registered_weights

    model = None
    try:
        if args.model and args.model != UNIFORM:
            model = Path(args.model)
            if args.model.startswith("runs:/"):
                model = download_model(args.model, Path(tempfile.mkdtemp(prefix="trajdiff-model-")))
            elif args.model.startswith("models:/"):  # the registry: only its weights-only .pt file is loaded
                model = download_registered_weights(args.model, Path(tempfile.mkdtemp(prefix="trajdiff-model-")))
            if not model.exists():
                logger.error("model file not found: %s", model)
                return 2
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
        result = solve_online(
            problem,
            p,
            model_path=model,
            n_samples=args.samples,
            workers=args.workers,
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
    except (ValueError, TrackingError) as err:  # a bad model file or URI (named), or options the model cannot take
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="trajdiff", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("solve", help="sample candidates from a model and warm-start the solver from them")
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
    s.add_argument("--samples", type=_positive_int, default=16, help="candidates to sample and solve (>= 1)")
    s.add_argument(
        "--workers", type=_positive_int, default=1, help="1 = solve in this process (fastest first solution)"
    )
    s.add_argument("--guidance", type=_weight, default=4.0, help="CFG weight w (>= 0; the paper: 4)")
    s.add_argument(
        "--sampler", choices=list(SAMPLERS), default="ddpm", help="reverse process (dpmpp2m: DPM-Solver++(2M))"
    )
    s.add_argument("--ddim-steps", type=_positive_int, default=50, help="steps of ddim and dpmpp2m (>= 1)")
    s.add_argument("--seed", type=int, default=0, help="seed of the sampling generator")
    s.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="denoiser under autocast")
    s.add_argument(
        "--project-steps",
        type=_nonnegative_int,
        default=0,
        metavar="M",
        help="terminal projection of the candidates before the solves: Adam steps on V at most "
        "(0 = none; the pipeline: 300)",
    )
    s.add_argument(
        "--project-lr", type=_positive_float, default=0.03, help="projection Adam step size (> 0; the pipeline: 0.03)"
    )
    s.add_argument(
        "--project-precision",
        choices=PROJECTION_PRECISIONS,
        default="fp32",
        help="projection arithmetic (the pipeline: fp32)",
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
    s.add_argument("--png", default="solve.png", help="where to draw the solutions ('' for none)")
    pr = sub.add_parser("profile", help="render a profile into params.yaml")
    pr.add_argument("name", choices=PROFILES)
    args = ap.parse_args(argv)
    from .logs import setup_logging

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
