"""Two-car reach-avoid: two unicycles swap corners past 2 discs without touching each other."""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from trajdiff.problems import register_problem
from trajdiff.problems.base import AGENT_RADIUS, GOAL_RADIUS, HINGE_TOL, Problem, concat_like, point_label
from trajdiff.problems.nlp import LiftedNLP, hinge

if TYPE_CHECKING:
    import torch  # the torch violation's types; torch itself loads where a function computes with it

# Car c starts at rest with heading 0 at STARTS[c] and must reach GOALS[c] [C].
STARTS = np.array([[0.0, 10.0], [10.0, 10.0]])
GOALS = np.array([[10.0, 0.0], [0.0, 0.0]])
MAX_SPEED = 2.0
CAR_CAR_DIST = 2 * AGENT_RADIUS


@register_problem
class TwoCar(Problem):
    """Spec §3. Parameters p = (o1_x, o1_y, o1_r, o2_x, o2_y, o2_r).

    x = (t_f, a_1^1, w_1^1, a_2^1, w_2^1, a_1^2, ...): per step car 1 then car 2.
    Condition features (6): 2 obstacle centres, 2 radii; scaled to [0, 1].
    """

    name = "twocar"
    label = "Two-car"
    draws_candidates = False  # two cars per candidate: draw the optima only
    n_channels = 4
    n_obstacles = 2
    param_dim = 6
    cond_dim = 6
    tf_nlp_bounds = (1.0, 20.0)
    tf_filter = 12.0
    tf_guess = (7.0, 12.0)
    kept_per_start = 0.93
    # The paper's Tables 1 and 2 (see Tabletop), spec §7.
    paper_table1 = {
        "constrained": {"mean": 2.72, "std": 20.30, "q25": 0.54, "feasible_permille": 0.4},
        "vanilla": {"mean": 10.99, "std": 35.59, "q25": 1.98, "feasible_permille": 0.0},
        "uniform": {"mean": 545.66, "std": 294.71, "q25": 353.96, "feasible_permille": 0.0},
    }
    paper_table2 = {
        "constrained": {"time_mean": 19.32, "time_std": 14.70, "time_q25": 8.99, "time_median": 15.33},
        "vanilla": {"time_mean": 18.82, "time_std": 14.33, "time_q25": 8.77, "time_median": 15.61},
        "uniform": {"time_mean": 46.17, "time_std": 20.63, "time_q25": 29.62, "time_median": 43.54},
    }

    def __init__(
        self,
        *,
        n_steps: int = 40,
        radius_range: tuple[float, float] = (0.5, 1.5),
        centre_range: tuple[float, float] = (2.0, 8.0),
        clearance_margin: float = 0.8,
        min_gap: float = 0.2,
        max_tries: int = 100_000,
    ):
        if n_steps < 2:
            raise ValueError(f"twocar n_steps must be >= 2, got {n_steps}")
        if not 0 < radius_range[0] <= radius_range[1]:
            raise ValueError(f"twocar radius_range must satisfy 0 < lo <= hi, got {radius_range}")
        self.n_steps = n_steps
        self.radius_range = tuple(radius_range)
        self.centre_range = tuple(centre_range)
        self.clearance_margin = clearance_margin
        self.min_gap = min_gap
        self.max_tries = max_tries

    # ===================================================================================
    # Instances
    # ===================================================================================
    def sample_instance(self, rng: np.random.Generator, batch: int = 64) -> np.ndarray:
        points = np.concatenate([STARTS, GOALS])
        for _ in range(max(1, self.max_tries // batch)):
            centres = rng.uniform(*self.centre_range, size=(batch, 2, 2))
            radii = rng.uniform(*self.radius_range, size=(batch, 2))
            # No obstacle within margin + r of any start or goal [C] ...
            d_pts = np.linalg.norm(centres[:, :, None] - points[None, None], axis=-1)  # [b, 2, 4]
            ok = np.all(d_pts >= (self.clearance_margin + radii)[..., None], axis=(1, 2))
            # ... and inflated discs neither overlap nor leave a gap < min_gap [ours].
            d = np.linalg.norm(centres[:, 0] - centres[:, 1], axis=-1)
            ok &= d >= radii.sum(1) + 2 * AGENT_RADIUS + self.min_gap
            idx = np.flatnonzero(ok)
            if idx.size:
                i = idx[0]
                return np.column_stack([centres[i], radii[i]]).ravel()
        raise RuntimeError(f"no twocar instance accepted in {self.max_tries} draws")

    @staticmethod
    def split_params(p):
        """p [..., 6] -> obstacles [..., 2, 3] (x, y, r)."""
        return p.reshape(*p.shape[:-1], 2, 3)

    def obstacles(self, p):
        return self.split_params(p)

    def condition_features(self, p):
        obs = self.split_params(p)
        cat = concat_like(p)
        return cat([obs[..., :2].reshape(*obs.shape[:-2], 4), obs[..., 2]], -1)

    def params_from_condition(self, c):
        B = c.shape[:-1]
        cat = concat_like(c)
        return cat([c[..., :4].reshape(*B, 2, 2), c[..., 4:6, None]], -1).reshape(*B, 6)

    def cond_bounds(self):
        lo = np.concatenate([np.full(4, self.centre_range[0]), np.full(2, self.radius_range[0])])
        hi = np.concatenate([np.full(4, self.centre_range[1]), np.full(2, self.radius_range[1])])
        if self.radius_range[0] == self.radius_range[1]:
            hi[4:] += 1.0
        return lo, hi

    # ===================================================================================
    # Torch violation (RK4 roll-out in closed form, vectorised over batch, cars and steps)
    # ===================================================================================
    def rollout(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """RK4 with zero-order-hold controls, in closed form over all steps at once.

        Within a step a and omega are constant, so RK4 integrates v' = a and theta' = omega
        exactly (v, theta are cumulative sums) and its stages k2 = k3 for the position:
        p_{n+1} = p_n + dt/6 (f(v_n, th_n) + 4 f(v_n + a dt/2, th_n + w dt/2) + f(v_{n+1}, th_{n+1}))
        with f = v (cos th, sin th). That is the same arithmetic as the stepwise RK4 of the NLP
        (`_step_function`; tests compare the two), with no Python loop over the horizon.
        """
        import torch

        B, N = x.shape[0], self.n_steps
        dt = (x[:, 0] / N).view(B, 1, 1)
        u = x[:, 1:].reshape(B, N, 2, 2)  # [B, n, car, (a, omega)]
        a, w = u[..., 0], u[..., 1]
        zero = x.new_zeros(B, 1, 2)
        v = torch.cat([zero, torch.cumsum(a * dt, 1)], 1)  # [B, N+1, car], cars start at rest
        th = torch.cat([zero, torch.cumsum(w * dt, 1)], 1)  # headings start at 0
        v0, th0, v1, th1 = v[:, :-1], th[:, :-1], v[:, 1:], th[:, 1:]
        vm, thm = v0 + 0.5 * dt * a, th0 + 0.5 * dt * w
        dx = dt / 6 * (v0 * torch.cos(th0) + 4 * vm * torch.cos(thm) + v1 * torch.cos(th1))
        dy = dt / 6 * (v0 * torch.sin(th0) + 4 * vm * torch.sin(thm) + v1 * torch.sin(th1))
        start = torch.as_tensor(STARTS, dtype=x.dtype, device=x.device)  # [car, 2]
        px = torch.cat([start[:, 0].expand(B, 1, 2), start[:, 0] + torch.cumsum(dx, 1)], 1)
        py = torch.cat([start[:, 1].expand(B, 1, 2), start[:, 1] + torch.cumsum(dy, 1)], 1)
        return torch.stack([px, py, v, th], -1)  # [B, N+1, car, (px, py, v, theta)]

    def violation_terms(self, x: torch.Tensor, p: torch.Tensor) -> dict[str, torch.Tensor]:
        import torch

        st = self.rollout(x, p)  # [B, N+1, 2, 4]
        pos, v = st[..., :2], st[..., 2]
        obs = self.split_params(p)  # [B, 2, 3]
        goals = torch.as_tensor(GOALS, dtype=x.dtype, device=x.device)
        # goal, per car: max(0, |p_N - goal|^2 - r_goal^2 - tol)
        goal_term = torch.relu(((pos[:, -1] - goals) ** 2).sum(-1) - GOAL_RADIUS**2 - HINGE_TOL).sum(-1)
        # obstacle j, car c, state n: max(0, (r_a + r_j)^2 - |p - o_j|^2 - tol)
        # (x and y apart: faster than broadcasting the [B, N+1, car, obs, 2] difference, and the same floats)
        dx = pos[:, :, :, None, 0] - obs[:, None, None, :, 0]
        dy = pos[:, :, :, None, 1] - obs[:, None, None, :, 1]
        d_obs = dx * dx + dy * dy  # [B, N+1, car, obs]
        r2 = (AGENT_RADIUS + obs[:, None, None, :, 2]) ** 2
        obs_term = torch.relu(r2 - d_obs - HINGE_TOL).sum((1, 2, 3))
        # car-car at every state, counted once: max(0, (2 r_a)^2 - |p^1 - p^2|^2 - tol)
        d_cc = ((pos[:, :, 0] - pos[:, :, 1]) ** 2).sum(-1)
        cc_term = torch.relu(CAR_CAR_DIST**2 - d_cc - HINGE_TOL).sum(-1)
        # speed at every state: max(0, v^2 - v_max^2 - tol)
        speed_term = torch.relu(v**2 - MAX_SPEED**2 - HINGE_TOL).sum((1, 2))
        return {"goal": goal_term, "obstacle": obs_term, "car_car": cc_term, "speed": speed_term}

    # ===================================================================================
    # CasADi: dynamics step, violation and the lifted NLP
    # ===================================================================================
    def _step_function(self) -> ca.Function:
        """RK4 step of one car, (s [4], u [2], dt) -> s+, shared by V and the NLP."""
        s, u, dt = ca.SX.sym("s", 4), ca.SX.sym("u", 2), ca.SX.sym("dt")

        def f(s_):  # unicycle, s = (px, py, v, theta), u = (a, omega) held over the step
            return ca.vertcat(s_[2] * ca.cos(s_[3]), s_[2] * ca.sin(s_[3]), u[0], u[1])

        # classical RK4 with zero-order-hold u
        k1 = f(s)
        k2 = f(s + 0.5 * dt * k1)
        k3 = f(s + 0.5 * dt * k2)
        k4 = f(s + dt * k3)
        return ca.Function("rk4", [s, u, dt], [s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])

    def _symbols(self):
        N = self.n_steps
        tf = ca.SX.sym("tf")
        U = ca.SX.sym("u", 4, N)  # column n = (a_1, w_1, a_2, w_2) at step n
        p = ca.SX.sym("p", self.param_dim)
        return tf, U, p

    @staticmethod
    def _start(c):
        return ca.DM([STARTS[c, 0], STARTS[c, 1], 0.0, 0.0])

    def casadi_violation(self):
        N, step = self.n_steps, self._step_function()
        tf, U, p = self._symbols()
        dt = tf / N
        traj = []
        for c in range(2):
            s, states = self._start(c), [self._start(c)]
            for n in range(N):
                s = step(s, U[2 * c : 2 * c + 2, n], dt)
                states.append(s)
            traj.append(states)
        goal_term = sum(hinge(ca.sumsqr(traj[c][-1][:2] - GOALS[c]) - GOAL_RADIUS**2 - HINGE_TOL) for c in range(2))
        obs_term, cc_term, speed_term = 0, 0, 0
        for j in range(2):
            ox, oy, r = p[3 * j], p[3 * j + 1], p[3 * j + 2]
            for c in range(2):
                for s in traj[c]:
                    obs_term += hinge((AGENT_RADIUS + r) ** 2 - ((s[0] - ox) ** 2 + (s[1] - oy) ** 2) - HINGE_TOL)
        for s1, s2 in zip(*traj):
            cc_term += hinge(CAR_CAR_DIST**2 - ca.sumsqr(s1[:2] - s2[:2]) - HINGE_TOL)
            speed_term += hinge(s1[2] ** 2 - MAX_SPEED**2 - HINGE_TOL) + hinge(s2[2] ** 2 - MAX_SPEED**2 - HINGE_TOL)
        x = ca.vertcat(tf, ca.vec(U))
        total = goal_term + obs_term + cc_term + speed_term
        return ca.Function(
            "V_twocar",
            [x, p],
            [total, goal_term, obs_term, cc_term, speed_term],
            ["x", "p"],
            ["V", "goal", "obstacle", "car_car", "speed"],
        )

    def lifted_nlp(self) -> LiftedNLP:
        """min t_f s.t. lifted RK4 dynamics, p_N = goal per car, clearances, |v| <= 2."""
        import torch

        N, step = self.n_steps, self._step_function()
        tf, U, p = self._symbols()
        S = ca.SX.sym("s", 8, N)  # lifted states s_1..s_N: car 1 (px, py, v, th), car 2 (...)
        dt = tf / N
        g, lbg, ubg = [], [], []

        def add(expr, lo, hi):
            g.append(expr)
            lbg.extend([lo] * expr.numel())
            ubg.extend([hi] * expr.numel())

        # --- dynamics: s_n = RK4(s_{n-1}, u_n, dt) for each car (defect = 0) -------------
        for c in range(2):
            prev = self._start(c)
            for n in range(N):
                cur = S[4 * c : 4 * c + 4, n]
                add(cur - step(prev, U[2 * c : 2 * c + 2, n], dt), 0.0, 0.0)
                prev = cur
        # --- goal: each car's terminal position equals its goal (the paper's h) ----------
        for c in range(2):
            add(S[4 * c : 4 * c + 2, N - 1] - GOALS[c], 0.0, 0.0)
        # --- obstacles: sqrt(|p - o_j|^2 + 1e-8) - (r_a + r_j) >= 0 per car, n = 1..N ----
        for j in range(2):
            ox, oy, r = p[3 * j], p[3 * j + 1], p[3 * j + 2]
            for c in range(2):
                d = ca.sqrt((S[4 * c, :] - ox) ** 2 + (S[4 * c + 1, :] - oy) ** 2 + 1e-8) - (AGENT_RADIUS + r)
                add(d.T, 0.0, np.inf)
        # --- car-car: the cars stay 2 r_a apart at every state -----------------------------
        d_cc = ca.sqrt((S[0, :] - S[4, :]) ** 2 + (S[1, :] - S[5, :]) ** 2 + 1e-8) - CAR_CAR_DIST
        add(d_cc.T, 0.0, np.inf)
        w = ca.vertcat(tf, ca.vec(U), ca.vec(S))
        # --- box bounds: t_f range, controls in [-1, 1], speeds |v| <= 2, rest free --------
        s_lo = np.tile([-np.inf, -np.inf, -MAX_SPEED, -np.inf] * 2, N)
        lbw = np.concatenate([[self.tf_nlp_bounds[0]], -np.ones(4 * N), s_lo])
        ubw = np.concatenate([[self.tf_nlp_bounds[1]], np.ones(4 * N), -s_lo])

        def init_w(x0, p0):
            st = self.rollout(torch.as_tensor(x0[None]), torch.as_tensor(p0[None]))[0, 1:].numpy()  # [N, 2, 4]
            return np.concatenate([x0, st.reshape(N, 8).ravel()])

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
        return {
            **{f"car {c} start {xy(s)}": s for c, s in enumerate(STARTS)},
            **{f"car {c} goal {xy(g)}": g for c, g in enumerate(GOALS)},
        }

    # ===================================================================================
    # Plot
    # ===================================================================================
    def plot(self, ax, p, xs=None, *, colors=("tab:blue", "tab:orange"), alpha=0.6):
        import matplotlib.patches as mpatches
        import torch

        for ox, oy, r in self.split_params(np.asarray(p, float)):
            ax.add_patch(mpatches.Circle((ox, oy), r, color="tab:red", alpha=0.45))
            ax.add_patch(mpatches.Circle((ox, oy), r + AGENT_RADIUS, fill=False, ls=":", color="tab:red"))
        for c in range(2):
            ax.plot(*STARTS[c], "s", color=colors[c], ms=6)
            ax.add_patch(mpatches.Circle(GOALS[c], GOAL_RADIUS, color=colors[c], alpha=0.5))
        if xs is not None and len(xs):
            xt = torch.as_tensor(np.asarray(xs, float))
            pos = self.rollout(xt, torch.as_tensor(np.asarray(p, float)).expand(len(xt), -1))[..., :2].numpy()
            for traj in pos:
                for c in range(2):
                    ax.plot(traj[:, c, 0], traj[:, c, 1], lw=1.0, alpha=alpha, color=colors[c])
        ax.set_xlim(-1, 11)
        ax.set_ylim(-1, 11)
        ax.set_aspect("equal")
        return ax
