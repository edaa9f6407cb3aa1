"""A third benchmark defined outside trajdiff (the plugin route): a planar double integrator past one disc.

Registered by naming it in params: problem.dint.implementation: "double_integrator:DoubleIntegrator"
(this folder on PYTHONPATH). Nothing in src/ or stages/ knows it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import torch

from trajdiff.problems import Problem
from trajdiff.problems.base import AGENT_RADIUS, GOAL_RADIUS, HINGE_TOL
from trajdiff.problems.nlp import LiftedNLP, hinge

START = np.array([0.0, 0.0])
GOAL = np.array([4.0, 4.0])


class DoubleIntegrator(Problem):
    """p'' = u, |u_i| <= 1, from rest at START to GOAL in minimum time, clear of one disc p = (o_x, o_y, r)."""

    name = "dint"
    label = "Double integrator"
    n_channels = 2
    n_obstacles = 1
    param_dim = 3
    cond_dim = 3
    tf_nlp_bounds = (1.0, 20.0)
    tf_filter = 12.0
    tf_guess = (5.0, 9.0)

    def __init__(self, *, n_steps: int = 10, radius_range: tuple[float, float] = (0.5, 1.0)):
        self.n_steps, self.radius_range = n_steps, tuple(radius_range)

    # ===================================================================================
    # Instances
    # ===================================================================================
    def sample_instance(self, rng):
        while True:  # a disc near the straight path that covers neither end point
            r = rng.uniform(*self.radius_range)
            c = rng.uniform(1.0, 3.0, size=2)
            if min(np.hypot(*(c - START)), np.hypot(*(c - GOAL))) > r + AGENT_RADIUS + 0.3:
                return np.array([c[0], c[1], r])

    def obstacles(self, p):
        return p.reshape(*p.shape[:-1], 1, 3)

    def condition_features(self, p):
        return p

    def params_from_condition(self, c):
        return c

    def cond_bounds(self):
        lo, hi = np.array([1.0, 1.0, self.radius_range[0]]), np.array([3.0, 3.0, self.radius_range[1]])
        hi[2] += 1.0 if lo[2] == hi[2] else 0.0
        return lo, hi

    def fixed_points(self, goal=None):
        return {"start": START, "goal": GOAL}

    # ===================================================================================
    # Torch violation: explicit Euler, v_n = v_{n-1} + dt u_n, q_n = q_{n-1} + dt v_{n-1}
    # ===================================================================================
    def rollout(self, x, p):
        B, N = x.shape[0], self.n_steps
        dt = (x[:, 0] / N).view(B, 1, 1)
        u = x[:, 1:].reshape(B, N, 2)
        vel = torch.cat([x.new_zeros(B, 1, 2), torch.cumsum(u * dt, dim=1)], dim=1)  # v_0..v_N
        start = torch.as_tensor(START, dtype=x.dtype, device=x.device).expand(B, 1, 2)
        pos = torch.cat([start, start + torch.cumsum(vel[:, :-1] * dt, dim=1)], dim=1)  # q_0..q_N
        return torch.cat([pos, vel], -1).unsqueeze(2)  # [B, N+1, 1, 4]

    def violation_terms(self, x, p):
        pos = self.rollout(x, p)[:, :, 0, :2]
        goal = torch.as_tensor(GOAL, dtype=x.dtype, device=x.device)
        # goal: max(0, |q_N - goal|^2 - r_goal^2 - tol)
        goal_term = torch.relu(((pos[:, -1] - goal) ** 2).sum(-1) - GOAL_RADIUS**2 - HINGE_TOL)
        # the disc at every state: max(0, (r_a + r)^2 - |q_n - o|^2 - tol)
        d = ((pos - p[:, None, :2]) ** 2).sum(-1)
        obs_term = torch.relu((AGENT_RADIUS + p[:, None, 2]) ** 2 - d - HINGE_TOL).sum(1)
        return {"goal": goal_term, "obstacle": obs_term}

    # ===================================================================================
    # CasADi: violation and the lifted NLP
    # ===================================================================================
    def _symbols(self):
        return ca.SX.sym("tf"), ca.SX.sym("u", 2, self.n_steps), ca.SX.sym("p", 3)

    def casadi_violation(self):
        tf, U, p = self._symbols()
        dt = tf / self.n_steps
        q, v, states = ca.DM(START), ca.DM.zeros(2), [ca.DM(START)]
        for n in range(self.n_steps):
            q, v = q + dt * v, v + dt * U[:, n]
            states.append(q)
        goal_term = hinge(ca.sumsqr(states[-1] - GOAL) - GOAL_RADIUS**2 - HINGE_TOL)
        obs_term = sum(hinge((AGENT_RADIUS + p[2]) ** 2 - ca.sumsqr(s - p[:2]) - HINGE_TOL) for s in states)
        x = ca.vertcat(tf, ca.vec(U))
        return ca.Function(
            "V_dint", [x, p], [goal_term + obs_term, goal_term, obs_term], ["x", "p"], ["V", "goal", "obstacle"]
        )

    def lifted_nlp(self):
        """min t_f s.t. lifted Euler dynamics, q_N = goal, clearance to the disc."""
        N = self.n_steps
        tf, U, p = self._symbols()
        S = ca.SX.sym("s", 4, N)  # lifted states (q, v)_1..N
        dt = tf / N
        g, lbg, ubg = [], [], []
        prev = ca.DM([*START, 0.0, 0.0])
        # --- dynamics: s_n = f(s_{n-1}, u_n) (defect = 0) -----------------------------------
        for n in range(N):
            g.append(S[:, n] - ca.vertcat(prev[:2] + dt * prev[2:], prev[2:] + dt * U[:, n]))
            lbg, ubg, prev = lbg + [0.0] * 4, ubg + [0.0] * 4, S[:, n]
        # --- goal: the terminal position is the goal ------------------------------------------
        g.append(S[:2, N - 1] - GOAL)
        lbg, ubg = lbg + [0.0, 0.0], ubg + [0.0, 0.0]
        # --- the disc: |q_n - o| - (r_a + r) >= 0, n = 1..N -------------------------------
        g.append((ca.sqrt((S[0, :] - p[0]) ** 2 + (S[1, :] - p[1]) ** 2 + 1e-8) - (AGENT_RADIUS + p[2])).T)
        lbg, ubg = lbg + [0.0] * N, ubg + [np.inf] * N
        w = ca.vertcat(tf, ca.vec(U), ca.vec(S))
        # --- box bounds: t_f range, controls in [-1, 1], states free --------------------------
        lbw = np.concatenate([[self.tf_nlp_bounds[0]], -np.ones(2 * N), np.full(4 * N, -np.inf)])
        ubw = np.concatenate([[self.tf_nlp_bounds[1]], np.ones(2 * N), np.full(4 * N, np.inf)])

        def init_w(x0, p0):
            st = self.rollout(torch.as_tensor(x0[None]), torch.as_tensor(p0[None]))[0, 1:, 0].numpy()
            return np.concatenate([x0, st.ravel()])

        return LiftedNLP(
            w=w,
            p=p,
            f=tf,
            g=ca.vertcat(*g),
            lbg=np.array(lbg),
            ubg=np.array(ubg),
            lbw=lbw,
            ubw=ubw,
            x_dim=self.x_dim,
            init_w=init_w,
        )

    # ===================================================================================
    # Plot
    # ===================================================================================
    def plot(self, ax, p, xs=None, *, colors=None, alpha=0.6):
        import matplotlib.patches as mpatches

        ax.add_patch(mpatches.Circle(p[:2], p[2], color="tab:red", alpha=0.45))
        ax.plot(*START, "ko", ms=4)
        ax.plot(*GOAL, "g*", ms=8)
        if xs is not None and len(xs):
            xt = torch.as_tensor(np.asarray(xs, float))
            pos = self.rollout(xt, torch.as_tensor(np.asarray(p, float)).expand(len(xt), -1))[:, :, 0, :2].numpy()
            for i, traj in enumerate(pos):
                ax.plot(
                    traj[:, 0],
                    traj[:, 1],
                    lw=1.0,
                    alpha=alpha,
                    color=None if colors is None else colors[i % len(colors)],
                )
        ax.set_aspect("equal")
        return ax
