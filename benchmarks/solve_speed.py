"""Benchmark: NLP solves per second and median solve time per problem, 1 vs 2 worker processes."""

import argparse
import time

import numpy as np

from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec, solve_many


def run(name: str, n_solves: int, workers: int, cluster: str | None = None) -> dict:
    problem = get_problem(name)
    _, p = problem.sample_instances(max(1, n_solves // 4), 50_000)
    P = np.repeat(p, 4, 0)[:n_solves]
    X0 = problem.random_guesses(np.random.default_rng(0), len(P))
    t0 = time.perf_counter()
    res = solve_many(SolverSpec(name), P, X0, workers=workers, progress=False, cluster=cluster)
    wall = time.perf_counter() - t0
    cpu = np.array([r.cpu_s for r in res])
    return {
        "solves_per_s": len(res) / wall,
        "median_cpu_s": float(np.median(cpu)),
        "success": float(np.mean([r.success for r in res])),
        "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--solves", type=int, default=400)
    ap.add_argument("--dask", action="store_true", help="also time a 2-worker local Dask cluster")
    args = ap.parse_args()
    print(f"{'problem':10s} {'workers':>7s} {'solves/s':>9s} {'median s':>9s} {'success':>8s}")
    for name in ("tabletop", "twocar"):
        rows = {w: run(name, args.solves, w) for w in (1, 2)}
        for w, r in rows.items():
            print(f"{name:10s} {w:7d} {r['solves_per_s']:9.1f} {r['median_cpu_s']:9.4f} {r['success']:8.3f}")
        print(
            f"{name:10s} speed-up 2 vs 1 workers: {rows[2]['solves_per_s'] / rows[1]['solves_per_s']:.2f}x "
            f"(includes worker start-up)"
        )
        if args.dask:
            from distributed import LocalCluster

            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
                r = run(name, args.solves, 2, cluster=c.scheduler_address)
            print(
                f"{name:10s} dask(2) {r['solves_per_s']:9.1f} {r['median_cpu_s']:9.4f} {r['success']:8.3f}  "
                f"= {r['solves_per_s'] / rows[2]['solves_per_s']:.2f}x the local pool (cluster start excluded)"
            )


if __name__ == "__main__":
    main()
