"""Tabletop manipulation: a planar end effector p' = u reaches a table corner past 4 discs."""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from trajdiff.problems import register_problem
from trajdiff.problems.base import AGENT_RADIUS, GOAL_RADIUS, HINGE_TOL, Problem, concat_like, point_label
from trajdiff.problems.nlp import LiftedNLP, hinge

if TYPE_CHECKING:
    import torch  # the torch violation's types; torch itself loads where a function computes with it

START = np.array([5.0, 5.0])
CORNERS = np.array([[1.0, 1.0], [1.0, 9.0], [9.0, 1.0], [9.0, 9.0]])
TABLE = (0.0, 10.0)


@register_problem
class Tabletop(Problem):
    """Spec §2. Parameters p = (goal_x, goal_y, o1_x, o1_y, o1_r, ..., o4_x, o4_y, o4_r).

    Condition features (14): 4 obstacle centres, 4 radii, goal; scaled to [0, 1].
    """

    name = "tabletop"
    label = "Tabletop"
    has_goal = True
    n_channels = 2
    n_obstacles = 4
    param_dim = 2 + 3 * 4
    cond_dim = 14
    tf_nlp_bounds = (1.0, 10.0)
    tf_filter = 5.4
    tf_guess = (4.0, 5.4)
    kept_per_start = 0.64
    # The paper's Table 1 (raw-sample violation V; feasible ratio in per mille) and Table 2 (seconds to a local
    # optimum, SNOPT warm start; success rate not reported), spec §7.
    paper_table1 = {
        "constrained": {"mean": 4.80, "std": 5.61, "q25": 0.04, "feasible_permille": 58.3},
        "vanilla": {"mean": 4.73, "std": 5.73, "q25": 0.11, "feasible_permille": 8.5},
        "uniform": {"mean": 32.20, "std": 3.73, "q25": 29.66, "feasible_permille": 0.0},
    }
    paper_table2 = {
        "constrained": {"time_mean": 7.63, "time_std": 16.99, "time_q25": 1.06, "time_median": 1.36},
        "vanilla": {"time_mean": 7.51, "time_std": 17.50, "time_q25": 0.73, "time_median": 1.37},
        "uniform": {"time_mean": 31.65, "time_std": 24.55, "time_q25": 14.81, "time_median": 22.72},
    }

    def __init__(
        self,
        *,
        n_steps: int = 80,
        radius_range: tuple[float, float] = (0.3, 1.0),
        clearance_margin: float = 0.8,
        min_gap: float = 0.2,
        max_tries: int = 100_000,
    ):
        if n_steps < 2:
            raise ValueError(f"tabletop n_steps must be >= 2, got {n_steps}")
        if not 0 < radius_range[0] <= radius_range[1]:
            raise ValueError(f"tabletop radius_range must satisfy 0 < lo <= hi, got {radius_range}")
        self.n_steps = n_steps
        self.radius_range = tuple(radius_range)
        self.clearance_margin = clearance_margin
        self.min_gap = min_gap
        self.max_tries = max_tries

    # ===================================================================================
    # Instances
    # ===================================================================================
    def sample_instance(self, rng: np.random.Generator, batch: int = 256) -> np.ndarray:
        # Rejection sampling, vectorised: draw `batch` candidates, keep the first accepted.
        for _ in range(max(1, self.max_tries // batch)):
            goal = CORNERS[rng.integers(4, size=batch)]  # [b, 2]
            radii = rng.uniform(*self.radius_range, size=(batch, 4))
            lo, hi = np.minimum(START, goal), np.maximum(START, goal)
            centres = rng.uniform(lo[:, None], hi[:, None], size=(batch, 4, 2))
            # One obstacle sits on the start-goal line, 30 %..100 % of the way [C].
            centres[:, 3] = START + rng.uniform(0.3, 1.0, size=(batch, 1)) * (goal - START)
            ok = np.flatnonzero(self._accept(goal, centres, radii))
            if ok.size:
                i = ok[0]
                return np.concatenate([goal[i], np.column_stack([centres[i], radii[i]]).ravel()])
        raise RuntimeError(f"no tabletop instance accepted in {self.max_tries} draws")

    def _accept(self, goal, centres, radii) -> np.ndarray:
        """Rejection rules for candidates goal [b, 2], centres [b, 4, 2], radii [b, 4] -> [b] bool."""
        ok = np.ones(len(goal), dtype=bool)
        # Keep start and goal clear: no obstacle within margin + r of either [C].
        for point in (START[None], goal):
            ok &= np.all(np.linalg.norm(centres - point[:, None], axis=-1) >= self.clearance_margin + radii, axis=1)
        # Discs inflated by the agent radius must neither overlap nor leave a gap < min_gap [ours].
        inflated = radii + AGENT_RADIUS
        d = np.linalg.norm(centres[:, :, None] - centres[:, None], axis=-1)
        need = inflated[:, :, None] + inflated[:, None] + self.min_gap
        iu = np.triu_indices(4, 1)
        return ok & np.all(d[:, iu[0], iu[1]] >= need[:, iu[0], iu[1]], axis=1)

    @staticmethod
    def split_params(p):
        """p [..., 14] -> goal [..., 2], obstacles [..., 4, 3] (x, y, r)."""
        return p[..., :2], p[..., 2:].reshape(*p.shape[:-1], 4, 3)

    def obstacles(self, p):
        return self.split_params(p)[1]

    def condition_features(self, p):
        goal, obs = self.split_params(p)
        centres = obs[..., :2].reshape(*obs.shape[:-2], 8)
        cat = concat_like(p)
        return cat([centres, obs[..., 2], goal], -1)

    def params_from_condition(self, c):
        B = c.shape[:-1]
        cat = concat_like(c)
        centres = c[..., :8].reshape(*B, 4, 2)
        obs = cat([centres, c[..., 8:12, None]], -1).reshape(*B, 12)
        return cat([c[..., 12:14], obs], -1)

    def cond_bounds(self):
        lo = np.concatenate([np.full(8, TABLE[0]), np.full(4, self.radius_range[0]), np.full(2, TABLE[0])])
        hi = np.concatenate([np.full(8, TABLE[1]), np.full(4, self.radius_range[1]), np.full(2, TABLE[1])])
        if self.radius_range[0] == self.radius_range[1]:
            hi[8:12] += 1.0
        return lo, hi

    # ===================================================================================
    # Torch violation (batched; exact Euler integration of p' = u is a cumulative sum)
    # ===================================================================================
    def rollout(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        import torch

        B, N = x.shape[0], self.n_steps
        dt = (x[:, 0] / N).view(B, 1, 1)
        u = x[:, 1:].reshape(B, N, 2)
        start = torch.as_tensor(START, dtype=x.dtype, device=x.device).expand(B, 1, 2)
        pos = torch.cat([start, start + torch.cumsum(u * dt, dim=1)], dim=1)  # [B, N+1, 2]
        return pos.unsqueeze(2)  # one agent

    def violation_terms(self, x: torch.Tensor, p: torch.Tensor) -> dict[str, torch.Tensor]:
        import torch

        pos = self.rollout(x, p)[:, :, 0]  # [B, N+1, 2]
        goal, obs = self.split_params(p)
        # goal: max(0, |p_N - goal|^2 - r_goal^2 - tol)
        d_goal = ((pos[:, -1] - goal) ** 2).sum(-1)
        goal_term = torch.relu(d_goal - GOAL_RADIUS**2 - HINGE_TOL)
        # obstacle j at every state n = 0..N: max(0, (r_a + r_j)^2 - |p_n - o_j|^2 - tol)
        # (x and y apart: 5x faster than broadcasting the [B, N+1, 4, 2] difference, and the same floats)
        dx, dy = pos[:, :, None, 0] - obs[:, None, :, 0], pos[:, :, None, 1] - obs[:, None, :, 1]
        d_obs = dx * dx + dy * dy  # [B, N+1, 4]
        r2 = (AGENT_RADIUS + obs[:, None, :, 2]) ** 2
        obs_term = torch.relu(r2 - d_obs - HINGE_TOL).sum((1, 2))
        return {"goal": goal_term, "obstacle": obs_term}

    # ===================================================================================
    # CasADi: dynamics step, violation and the lifted NLP
    # ===================================================================================
    @staticmethod
    def _step(pos, u, dt):
        """Exact integration of p' = u over one step with zero-order-hold u."""
        return pos + dt * u

    def _symbols(self):
        N = self.n_steps
        tf = ca.SX.sym("tf")
        U = ca.SX.sym("u", 2, N)  # column n = (u_x^n, u_y^n): the stored order column-major
        p = ca.SX.sym("p", self.param_dim)
        return tf, U, p

    def _obstacles(self, p):
        return [(p[2 + 3 * j], p[3 + 3 * j], p[4 + 3 * j]) for j in range(self.n_obstacles)]

    def casadi_violation(self):
        tf, U, p = self._symbols()
        dt = tf / self.n_steps
        pos, states = ca.DM(START), [ca.DM(START)]
        for n in range(self.n_steps):
            pos = self._step(pos, U[:, n], dt)
            states.append(pos)
        goal = p[0:2]
        goal_term = hinge(ca.sumsqr(states[-1] - goal) - GOAL_RADIUS**2 - HINGE_TOL)
        obs_term = 0
        for ox, oy, r in self._obstacles(p):
            for s in states:
                obs_term += hinge((AGENT_RADIUS + r) ** 2 - ((s[0] - ox) ** 2 + (s[1] - oy) ** 2) - HINGE_TOL)
        x = ca.vertcat(tf, ca.vec(U))
        return ca.Function(
            "V_tabletop", [x, p], [goal_term + obs_term, goal_term, obs_term], ["x", "p"], ["V", "goal", "obstacle"]
        )

    def lifted_nlp(self) -> LiftedNLP:
        """min t_f s.t. lifted Euler dynamics, p_N = goal, clearance to every disc."""
        N = self.n_steps
        tf, U, p = self._symbols()
        P = ca.SX.sym("pos", 2, N)  # lifted states p_1..p_N
        dt = tf / N
        g, lbg, ubg = [], [], []
        prev = ca.DM(START)
        # --- dynamics: p_n = p_{n-1} + dt u_n (defect = 0) -----------------------------
        for n in range(N):
            g.append(P[:, n] - self._step(prev, U[:, n], dt))
            lbg += [0.0, 0.0]
            ubg += [0.0, 0.0]
            prev = P[:, n]
        # --- goal: terminal position equals the goal (the paper's equality h) ----------
        g.append(P[:, N - 1] - p[0:2])
        lbg += [0.0, 0.0]
        ubg += [0.0, 0.0]
        # --- obstacles: sqrt(|p_n - o_j|^2 + 1e-8) - (r_a + r_j) >= 0, n = 1..N ----------
        for ox, oy, r in self._obstacles(p):
            d = ca.sqrt((P[0, :] - ox) ** 2 + (P[1, :] - oy) ** 2 + 1e-8) - (AGENT_RADIUS + r)
            g.append(d.T)
            lbg += [0.0] * N
            ubg += [np.inf] * N
        w = ca.vertcat(tf, ca.vec(U), ca.vec(P))
        # --- box bounds: t_f within the NLP range, controls in [-1, 1], states free ------
        lbw = np.concatenate([[self.tf_nlp_bounds[0]], -np.ones(2 * N), np.full(2 * N, -np.inf)])
        ubw = np.concatenate([[self.tf_nlp_bounds[1]], np.ones(2 * N), np.full(2 * N, np.inf)])

        def init_w(x0, p0):
            u = x0[1:].reshape(N, 2)
            pos = START + np.cumsum(u * x0[0] / N, axis=0)
            return np.concatenate([x0, pos.ravel()])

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
    # User input
    # ===================================================================================
    def fixed_points(self, goal=None):
        xy = point_label
        points = {f"start {xy(START)}": START}
        if goal is not None:
            points[f"goal {xy(goal)}"] = np.asarray(goal, float)
        return points

    def check_goal(self, goal):
        if goal is None or len(goal) != 2:
            raise ValueError("tabletop needs --goal X Y")
        if not all(TABLE[0] <= g <= TABLE[1] for g in goal):
            raise ValueError(f"the goal ({goal[0]:g}, {goal[1]:g}) is off the table [{TABLE[0]:g}, {TABLE[1]:g}]²")

    # ===================================================================================
    # Plot
    # ===================================================================================
    def plot(self, ax, p, xs=None, *, colors=None, alpha=0.6):
        import matplotlib.patches as mpatches
        import torch

        goal, obs = self.split_params(np.asarray(p, float))
        ax.add_patch(mpatches.Rectangle((0, 0), 10, 10, fill=False, lw=1.0, color="0.3"))
        for ox, oy, r in obs:
            ax.add_patch(mpatches.Circle((ox, oy), r, color="tab:red", alpha=0.45))
            ax.add_patch(mpatches.Circle((ox, oy), r + AGENT_RADIUS, fill=False, ls=":", color="tab:red"))
        ax.add_patch(mpatches.Circle(goal, GOAL_RADIUS, color="tab:green", alpha=0.6))
        ax.plot(*START, "ko", ms=4)
        if xs is not None and len(xs):
            xt = torch.as_tensor(np.asarray(xs, float))
            pos = self.rollout(xt, torch.as_tensor(np.asarray(p, float)).expand(len(xt), -1))[:, :, 0].numpy()
            for i, traj in enumerate(pos):
                c = None if colors is None else colors[i % len(colors)]
                ax.plot(traj[:, 0], traj[:, 1], lw=1.0, alpha=alpha, color=c)
        ax.set_xlim(-0.5, 10.5)
        ax.set_ylim(-0.5, 10.5)
        ax.set_aspect("equal")
        return ax
