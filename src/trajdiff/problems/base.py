"""The interface every benchmark problem implements, plus the shared normaliser."""

from __future__ import annotations

import abc
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

# Tolerance inside every hinge of V and the feasibility threshold (spec §1, the authors' code).
HINGE_TOL = 1e-3
FEASIBLE_TOL = 1e-3
AGENT_RADIUS = 0.2
GOAL_RADIUS = 0.2


def is_tensor(x) -> bool:
    """x is a torch tensor; never loads torch (no tensor exists before torch is imported)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def concat_like(ref):
    """torch.cat for a tensor `ref`, np.concatenate for anything else (torch stays unloaded for arrays)."""
    if is_tensor(ref):
        import torch

        return torch.cat
    return np.concatenate


def point_label(pt) -> str:
    """'(x, y)' with one decimal: how error messages name a start or goal."""
    return f"({float(pt[0]):.1f}, {float(pt[1]):.1f})"


X_KEYS = ("x_lo", "x_hi", "y_lo", "y_hi")
BOX_KEYS = ("box_lo", "box_hi")


@dataclass(frozen=True)
class Normaliser:
    """Affine maps x <-> normalised z and physical parameters -> condition y in [0, 1].

    z = 2 (x - x_lo) / (x_hi - x_lo) - 1 per component: the box normaliser has x_lo, x_hi = the physical box (z in
    [-1, 1]); the standard one has x_lo, x_hi = mean -+ std (z = (x - mean) / std) and box_lo, box_hi = the box.

    Attributes:
        x_lo, x_hi: per-component points mapped to -1 and +1, shape [D].
        y_lo, y_hi: per-component bounds of the condition vector, shape [d_y].
        box_lo, box_hi: physical bounds every sample must respect, shape [D]; None: x_lo, x_hi.
    """

    x_lo: np.ndarray
    x_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    box_lo: np.ndarray | None = None
    box_hi: np.ndarray | None = None

    def __post_init__(self):
        if self.box_lo is None:
            object.__setattr__(self, "box_lo", self.x_lo)
        if self.box_hi is None:
            object.__setattr__(self, "box_hi", self.x_hi)

    @property
    def is_box(self) -> bool:
        """True when the clip box is the x bounds themselves (z in [-1, 1]: the box normaliser)."""
        return bool(np.array_equal(self.box_lo, self.x_lo) and np.array_equal(self.box_hi, self.x_hi))

    def x_to_unit(self, x):
        """Physical x [..., D] -> normalised z (numpy or torch); [-1, 1] for the box normaliser."""
        lo, hi = self._like(x, self.x_lo), self._like(x, self.x_hi)
        return 2.0 * (x - lo) / (hi - lo) - 1.0

    def x_from_unit(self, z):
        """Normalised z [..., D] -> physical x (numpy or torch)."""
        lo, hi = self._like(z, self.x_lo), self._like(z, self.x_hi)
        return lo + (z + 1.0) * 0.5 * (hi - lo)

    def unit_bounds(self, ref=None):
        """The clip box in normalised space, (x_to_unit(box_lo), x_to_unit(box_hi)), computed in float64.

        Exactly -1 and +1 for the box normaliser (2 (hi - lo) / (hi - lo) - 1 == 1 in floating point).

        Args:
            ref: a tensor whose dtype and device the bounds take; None gives float64 numpy arrays.
        Returns:
            (z_lo, z_hi), each shape [D].
        """
        z_lo, z_hi = self.x_to_unit(np.asarray(self.box_lo)), self.x_to_unit(np.asarray(self.box_hi))
        if ref is None:
            return z_lo, z_hi
        return self._like(ref, z_lo), self._like(ref, z_hi)

    def y_to_unit(self, y):
        """Condition features in physical units [..., d_y] -> [0, 1]."""
        lo, hi = self._like(y, self.y_lo), self._like(y, self.y_hi)
        return (y - lo) / (hi - lo)

    def y_from_unit(self, u):
        """[0, 1] condition [..., d_y] -> features in physical units."""
        lo, hi = self._like(u, self.y_lo), self._like(u, self.y_hi)
        return lo + u * (hi - lo)

    @staticmethod
    def _like(ref, arr: np.ndarray):
        if is_tensor(ref):
            import torch

            return torch.as_tensor(arr, dtype=ref.dtype, device=ref.device)
        return arr

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able dict: exactly the x and y keys for the box normaliser, plus box_lo, box_hi otherwise."""
        keys = X_KEYS if self.is_box else X_KEYS + BOX_KEYS
        return {k: np.asarray(getattr(self, k)).tolist() for k in keys}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normaliser:
        """The inverse of to_dict; a dict without box_lo, box_hi (the older format) has the box x_lo, x_hi."""
        keys = X_KEYS + tuple(k for k in BOX_KEYS if k in d)
        return cls(**{k: np.asarray(d[k], dtype=np.float64) for k in keys})


class Problem(abc.ABC):
    """A parametric trajectory optimisation problem P_y (paper Eq. 1).

    x = (t_f, controls) with N piecewise-constant control steps of C channels,
    stored as (t_f, u^1_1..u^1_C, u^2_1, ...). p is the physical parameter
    vector (the CasADi parameters); y is the condition features derived from p.
    """

    name: str
    label: str  # the report's heading, e.g. "Two-car"
    n_steps: int
    n_channels: int
    n_obstacles: int
    param_dim: int
    cond_dim: int
    tf_nlp_bounds: tuple[float, float]
    tf_filter: float
    tf_guess: tuple[float, float]
    has_goal: bool = False  # p carries a goal the user gives (`trajdiff solve --goal X Y`)
    draws_candidates: bool = True  # plot() can draw many trajectories legibly on one instance
    # Solutions kept per random start (dedupe and the t_f filter): python -m trajdiff.estimate's prior of the
    # training set's size (generate's metrics measure it: metrics/generate/<problem>.json).
    kept_per_start: float = 0.75
    # The paper's reported numbers (Tables 1 and 2), {method: {stat: value}}, printed beside ours; {} if none.
    paper_table1: dict = {}
    paper_table2: dict = {}

    def options(self) -> dict:
        """The constructor's keyword options, as params.problem.<name> holds them."""
        return {"n_steps": self.n_steps, "radius_range": tuple(self.radius_range)}

    @property
    def x_dim(self) -> int:
        return 1 + self.n_steps * self.n_channels

    # ---- instances -----------------------------------------------------------------
    @abc.abstractmethod
    def sample_instance(self, rng: np.random.Generator) -> np.ndarray:
        """One parameter vector p [param_dim], with the spec's rejection rules."""

    def sample_instances(self, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Instances with seeds seed..seed+n-1, each from its own generator.

        Returns:
            seeds [n] int64 and parameters p [n, param_dim] float64. Instance i does
            not depend on n, so splits from disjoint seed ranges never overlap.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        seeds = np.arange(seed, seed + n, dtype=np.int64)
        params = (
            np.stack([self.sample_instance(np.random.default_rng(int(s))) for s in seeds])
            if n
            else np.zeros((0, self.param_dim))
        )
        return seeds, params

    @abc.abstractmethod
    def obstacles(self, p):
        """Obstacle discs of p [..., param_dim] -> [..., n_obstacles, 3] (x, y, r)."""

    @abc.abstractmethod
    def condition_features(self, p):
        """Physical parameters p [..., param_dim] -> condition features [..., cond_dim]."""

    @abc.abstractmethod
    def params_from_condition(self, c):
        """The inverse of condition_features: [..., cond_dim] -> p [..., param_dim]."""

    @abc.abstractmethod
    def cond_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Fixed physical bounds of the condition features (lo, hi), shape [cond_dim]."""

    def normaliser(self, tf_lo: float | None = None) -> Normaliser:
        """Normaliser with t_f in [tf_lo (data minimum), tf_filter] and controls in [-1, 1]."""
        lo = np.full(self.x_dim, -1.0)
        hi = np.full(self.x_dim, 1.0)
        lo[0] = self.tf_guess[0] if tf_lo is None else tf_lo
        hi[0] = self.tf_filter
        if not lo[0] < hi[0]:
            raise ValueError(f"tf_lo={lo[0]} must be below the objective filter {hi[0]}")
        y_lo, y_hi = self.cond_bounds()
        return Normaliser(lo, hi, y_lo, y_hi)

    def random_guesses(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n uniform random initial guesses: t_f in tf_guess, controls in [-1, 1]."""
        x = rng.uniform(-1.0, 1.0, size=(n, self.x_dim))
        x[:, 0] = rng.uniform(*self.tf_guess, size=n)
        return x

    # ---- serialisation and user input ---------------------------------------------------
    def param_columns(self, p: np.ndarray) -> dict[str, list]:
        """problems.parquet columns of parameters p [n, param_dim]: the goal (if any), then the obstacles."""
        cols = {"goal": np.asarray(p)[:, :2].tolist()} if self.has_goal else {}
        cols["obstacles"] = self.obstacles(p).tolist()
        return cols

    def params_from_columns(self, table) -> np.ndarray:
        """The inverse of param_columns: a frame with those columns -> p [n, param_dim]."""
        obs = np.stack([np.stack(o) for o in table.obstacles]).reshape(len(table), -1)
        return np.concatenate([np.stack(table.goal.to_numpy()), obs], 1) if self.has_goal else obs

    def fixed_points(self, goal=None) -> dict[str, np.ndarray]:
        """The named points no obstacle may cover (starts and goals); `goal` where the user gives one."""
        return {}

    def check_goal(self, goal) -> None:
        """Raise ValueError if a user-given goal is not allowed (problems with a goal override this)."""
        if goal is not None:
            raise ValueError(f"{self.name} has fixed goals; drop --goal")

    def params_from_user(self, *, goal=None, obstacles) -> np.ndarray:
        """The parameter vector p of an instance given in physical units: (goal, obstacles flattened)."""
        obs = np.asarray(obstacles, float).ravel()
        return np.concatenate([np.asarray(goal, float), obs]) if self.has_goal else obs

    # ---- torch violation -------------------------------------------------------------
    @abc.abstractmethod
    def rollout(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """States at n = 0..N, [B, N+1, n_agents, state_dim], batched over B."""

    @abc.abstractmethod
    def violation_terms(self, x: torch.Tensor, p: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-term violation, each [B], physical units, differentiable."""

    def violation(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """V(x, y) = sum of hinge terms (paper's V), [B]."""
        return sum(self.violation_terms(x, p).values())

    def model_violation(self, norm: Normaliser):
        """V as the diffusion model sees it: (x in [-1, 1] [B, D], y in [0, 1] [B, d_y]) -> V [B]."""

        def violation_fn(x_unit: torch.Tensor, y_unit: torch.Tensor) -> torch.Tensor:
            return self.violation(norm.x_from_unit(x_unit), self.params_from_condition(norm.y_from_unit(y_unit)))

        return violation_fn

    # ---- CasADi ------------------------------------------------------------------------
    @abc.abstractmethod
    def casadi_violation(self):
        """casadi.Function (x [D], p [P]) -> (V, term_1, ...), built from the NLP's pieces."""

    @abc.abstractmethod
    def lifted_nlp(self):
        """The NLP in lifted form (nlp.LiftedNLP): decision variables x first, then lifted states."""

    def build_solver(self, *, method: str = "ipopt", options: dict | None = None, tie_break: str = "none"):
        """A parametric solver (nlp.ParametricSolver) with .solve(p, x0) -> SolveResult."""
        from trajdiff.problems.nlp import ParametricSolver

        return ParametricSolver(
            self.lifted_nlp(), method=method, options=options, tie_break=tie_break, n_channels=self.n_channels
        )

    # ---- plotting --------------------------------------------------------------------
    @abc.abstractmethod
    def plot(self, ax, p: np.ndarray, xs: np.ndarray | None = None, *, colors=None, alpha: float = 0.6):
        """Draw one instance p and any number of trajectories xs [M, D] onto ax."""
