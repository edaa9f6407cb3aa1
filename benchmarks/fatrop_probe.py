"""Probe (issue 35 item 5): fatrop on a stage-ordered tabletop transcription against the project's IPOPT, on val.

A prototype, not the pipeline's solver: the tabletop NLP of `Tabletop.lifted_nlp` written again stage by stage, as
fatrop's structure detection needs it (x_k = (p_k, t_f), u_k; in each stage the gap-closing constraint first, then
that stage's path constraints: the start at k = 0, the four discs at k >= 1; the goal with the last state), from
the problem's own step (`Tabletop._step`) and discs (`Tabletop._obstacles`). Both solvers start from the same
uniform random guesses on the first val instances; the probe prints each one's success rate, median wall time and
iterations, how often both reach the same optimum (t_f within a relative 1e-5), and, as a check that the two
transcriptions are one NLP, the largest violation of the stage constraints at IPOPT's converged optima.

    .venv/bin/python benchmarks/fatrop_probe.py --instances 10 --starts 3
"""

import argparse
import time

import casadi as ca
import numpy as np

from trajdiff.dataset.generate import split_instances
from trajdiff.problems import get_problem
from trajdiff.problems.base import AGENT_RADIUS
from trajdiff.problems.tabletop import START
from trajdiff.solving.parallel import SolverSpec


def stage_nlp(problem):
    """(nlp dict, lbg, ubg, lbw, ubw, equality flags) of the stage-ordered tabletop transcription."""
    N, p = problem.n_steps, ca.SX.sym("p", problem.param_dim)
    X = [ca.SX.sym(f"x{k}", 3) for k in range(N + 1)]  # (p_x, p_y, t_f)
    U = [ca.SX.sym(f"u{k}", 2) for k in range(N)]
    discs = problem._obstacles(p)

    def clearance(x):  # the lifted NLP's disc constraints, >= 0
        return [ca.sqrt((x[0] - ox) ** 2 + (x[1] - oy) ** 2 + 1e-8) - (AGENT_RADIUS + r) for ox, oy, r in discs]

    w, g, lbg, ubg, eq = [], [], [], [], []

    def add(expr, lo, hi, is_eq):
        g.append(expr)
        lbg.extend(lo), ubg.extend(hi), eq.extend(is_eq)

    nd = len(discs)
    for k in range(N):
        w += [X[k], U[k]]
        add(X[k + 1] - ca.vertcat(problem._step(X[k][:2], U[k], X[k][2] / N), X[k][2]), [0] * 3, [0] * 3, [True] * 3)
        if k == 0:
            add(X[0][:2] - ca.DM(START), [0, 0], [0, 0], [True, True])
        else:
            add(ca.vertcat(*clearance(X[k])), [0] * nd, [np.inf] * nd, [False] * nd)
    w.append(X[N])
    add(
        ca.vertcat(*clearance(X[N]), X[N][:2] - p[:2]),
        [0] * nd + [0, 0],
        [np.inf] * nd + [0, 0],
        [False] * nd + [True] * 2,
    )
    lo, hi = problem.tf_nlp_bounds
    lbw = np.array([-np.inf, -np.inf, lo, -1, -1] * N + [-np.inf, -np.inf, lo])
    ubw = np.array([np.inf, np.inf, hi, 1, 1] * N + [np.inf, np.inf, hi])
    nlp = dict(x=ca.vertcat(*w), p=p, f=X[0][2], g=ca.vertcat(*g))
    return nlp, np.array(lbg, float), np.array(ubg, float), lbw, ubw, eq


def stage_guess(problem, x0):
    """The stage-ordered w0 of a stored-order guess x0 = (t_f, u): positions rolled out from the controls."""
    N, tf, u = problem.n_steps, x0[0], x0[1:].reshape(problem.n_steps, 2)
    pos = np.vstack([START, START + np.cumsum(u * tf / N, 0)])
    return np.concatenate([np.r_[pos[k], tf, u[k]] if k < N else np.r_[pos[k], tf] for k in range(N + 1)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", type=int, default=10, help="the first val instances (data seed 0)")
    ap.add_argument("--starts", type=int, default=3, help="uniform random guesses per instance")
    args = ap.parse_args()
    problem = get_problem("tabletop")
    nlp, lbg, ubg, lbw, ubw, eq = stage_nlp(problem)
    opts = {"structure_detection": "auto", "equality": eq, "expand": True, "print_time": False}
    fatrop = ca.nlpsol("fatrop", "fatrop", nlp, {**opts, "fatrop.print_level": 0, "fatrop.tol": 1e-6})
    ipopt = SolverSpec.for_problem(problem, method="ipopt", max_iter=500).build()
    g_of = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
    worst = 0.0  # the stage constraints' largest violation at IPOPT's converged optima
    val = split_instances(problem, seed=0, n_train=0, n_val=args.instances, n_test=0)
    rng, rows = np.random.default_rng(0), []
    for p in val.p:
        for x0 in problem.random_guesses(rng, args.starts):
            ref = ipopt.solve(p, x0)
            if ref.success:
                g = np.asarray(g_of(stage_guess(problem, ref.x), p)).ravel()
                worst = max(worst, float(np.max(np.maximum(lbg - g, 0) + np.maximum(g - ubg, 0))))
            t0 = time.perf_counter()
            sol = fatrop(x0=np.clip(stage_guess(problem, x0), lbw, ubw), p=p, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
            wall, st = time.perf_counter() - t0, fatrop.stats()
            rows.append((ref.success, ref.objective, ref.wall_s, ref.iterations, st["success"], float(sol["f"]), wall,
                         st.get("iter_count", -1)))  # fmt: skip
    a = np.array(rows, dtype=float)
    both = (a[:, 0] == 1) & (a[:, 4] == 1)
    same = both & (np.abs(a[:, 1] - a[:, 5]) <= 1e-5 * np.abs(a[:, 1]))
    print(f"{len(a)} solves from the same guesses ({args.instances} val instances x {args.starts})")
    print(
        f"ipopt : success {a[:, 0].mean():.3f}, median {1e3 * np.median(a[:, 2]):.1f} ms, {np.median(a[:, 3]):.0f} it"
    )
    print(
        f"fatrop: success {a[:, 4].mean():.3f}, median {1e3 * np.median(a[:, 6]):.1f} ms, {np.median(a[:, 7]):.0f} it"
    )
    print(f"stage constraints at IPOPT's optima: largest violation {worst:.1e}")
    print(f"same optimum {same.mean():.3f}; fatrop's t_f lower {(both & (a[:, 5] < a[:, 1] * (1 - 1e-5))).mean():.3f}")


if __name__ == "__main__":
    main()
