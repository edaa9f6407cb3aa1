"""Time to the first feasible candidate before any solve of `trajdiff solve` with a projection or a guidance (#11).

Calls trajdiff.online.instance.solve_online on the README's tabletop instance, one warm-up call and then --repeats timed
ones, and prints one JSON line of medians: model loading (0 with --preload), sampling (loading included),
projection, their sum, the candidates feasible straight after the projection, the time to the first feasible
solve, and per call the lowest t_f of a feasible candidate (before any solve) and of the optima (after the solves).

    .venv/bin/python benchmarks/online_first_feasible.py --model uniform --samples 16 --project-steps 300
    .venv/bin/python benchmarks/online_first_feasible.py --model models/tabletop/constrained-0.pt --preload \
        --sampler ddim --ddim-steps 10 --project-steps 300   # the model loaded once, as a server would
    .venv/bin/python benchmarks/online_first_feasible.py --model models/tabletop/constrained-0.pt --project-steps 0 \
        --guide-steps 50 --guide-scale 1.0     # the default profile's tabletop guidance, ddpm sampling
"""

import argparse
import json
import statistics

import torch

from trajdiff.online.instance import LoadedModel, make_params, solve_online
from trajdiff.problems import FEASIBLE_TOL, get_problem

OBSTACLES = [[6.5, 6.5, 0.6], [7.5, 5.2, 0.5], [5.3, 7.6, 0.4], [8.0, 8.0, 0.3]]


def best_feasible_candidate_tf(res) -> float | None:
    """The lowest t_f (the objective) among the candidates feasible before any solve, or None."""
    if res.candidate_violation is None or not (res.candidate_violation < FEASIBLE_TOL).any():
        return None
    return float(res.candidates[res.candidate_violation < FEASIBLE_TOL, 0].min())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="uniform", help="a train-stage tabletop model file, or 'uniform'")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--sampler", choices=["ddpm", "ddim"], default="ddpm")
    ap.add_argument("--ddim-steps", type=int, default=50)
    ap.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="denoiser under autocast")
    ap.add_argument("--project-steps", type=int, default=300)
    ap.add_argument("--project-lr", type=float, default=0.03)
    ap.add_argument("--project-precision", choices=["fp32", "fp64"], default="fp32")
    ap.add_argument("--guide-steps", type=int, default=0, help="violation guidance of the last k steps (0: none)")
    ap.add_argument("--guide-scale", type=float, default=1.0)
    ap.add_argument("--guide-max-move", type=float, default=0.05)
    ap.add_argument(
        "--preload", action="store_true", help="load the model once (online.LoadedModel), not in every timed call"
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    problem = get_problem("tabletop")
    p = make_params(problem, goal=[9, 9], obstacles=OBSTACLES)
    model = None if args.model == "uniform" else args.model
    if model is not None and args.preload:
        model = LoadedModel.load(model, problem)
    runs = []
    for seed in range(args.repeats + 1):  # seed 0: warm-up, not counted
        res = solve_online(
            problem,
            p,
            model_path=model,
            n_samples=args.samples,
            sampler=args.sampler,
            ddim_steps=args.ddim_steps,
            precision=args.precision,
            seed=seed,
            threads=args.threads,
            project_steps=args.project_steps,
            project_lr=args.project_lr,
            project_precision=args.project_precision,
            guide={"last_steps": args.guide_steps, "scale": args.guide_scale, "max_move": args.guide_max_move}
            if args.guide_steps
            else None,
        )
        runs.append(res)
    runs = runs[1:]
    med = lambda values: statistics.median(values) if values else None  # noqa: E731
    print(
        json.dumps(
            {
                **vars(args),
                "load_s": med([r.load_s for r in runs]),
                "sample_s": med([r.sample_s for r in runs]),
                "project_s": med([r.project_s for r in runs]),
                "sample_plus_project_s": med([r.sample_s + r.project_s for r in runs]),
                "n_feasible_before_solve": [r.n_feasible_before_solve for r in runs],
                "time_to_first_feasible_candidate_s": [r.time_to_first_feasible_candidate_s for r in runs],
                "time_to_first_feasible_solve_s": [r.time_to_first_feasible_s for r in runs],
                "best_feasible_candidate_tf": [best_feasible_candidate_tf(r) for r in runs],  # before any solve
                "best_optimum_tf": [r.optima[0].objective if r.optima else None for r in runs],  # after the solves
            }
        )
    )


if __name__ == "__main__":
    main()
