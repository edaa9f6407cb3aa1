"""Violation guidance: in the last reverse steps, move each step's mean against the gradient of V at x0_hat."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ViolationGuidance:
    """Gradient guidance by the constraint violation V, applied inside the DDPM reverse process.

    At a reverse step t < last_steps, with x0_hat the (clipped) clean estimate of that step and
    g = grad_{x0_hat} V(x0_hat, y) (normalised space), the step's mean moves by

        mu_t <- mu_t - clamp(scale * sigma_t * g / rms(g), -max_move, max_move)        (per row, per component)

    before the step's noise sigma_t z is added. sigma_t is the step's noise std (sqrt(beta_t) or the posterior
    std, as the sampler's `variance`), so a move is a multiple `scale` of the noise the step injects: the model's
    next steps can still pull a moved sample back towards the data (the trust-region idea of manifold-constrained
    guidance), and max_move bounds every component's move per step. rms(g) normalises the direction per row: V's
    raw gradient differs by orders of magnitude between problems (issue #10: 17 m vs 0.9 m per unit of error).
    Rows whose x0_hat is feasible (g == 0) are not moved.

    The gradient flows through x0_hat only, not through the network (d x0_hat / d x_t is taken as the identity
    direction): that costs one V evaluation and its backward per guided step and row, about one network forward,
    whereas the gradient through the network (DPS) needs a backward pass of the denoiser, 2-3 forwards.

    Attributes:
        violation_fn: (x_unit [B, D], y_unit [B, d_y]) -> V [B], differentiable (Problem.model_violation).
        last_steps: k, the number of final reverse steps that are guided (t = k-1 .. 0); 0 = off.
        scale: the move's rms as a multiple of sigma_t (0 = off).
        max_move: the largest move of one component in one step (normalised units).
    """

    violation_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    last_steps: int = 0
    scale: float = 0.0
    max_move: float = 0.05

    def __post_init__(self):
        if self.last_steps < 0 or not self.scale >= 0 or not self.max_move > 0:
            raise ValueError(
                f"guidance needs last_steps >= 0, scale >= 0 and max_move > 0, got last_steps={self.last_steps}, "
                f"scale={self.scale}, max_move={self.max_move}"
            )

    @property
    def active(self) -> bool:
        return self.last_steps > 0 and self.scale > 0

    def applies(self, step: int) -> bool:
        return self.active and step < self.last_steps

    def mean_shift(self, x0_hat: torch.Tensor, y: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """What to subtract from the step's mean.

        Args:
            x0_hat: [B, D] clean estimate of the step (normalised).  y: [B, d_y] normalised conditions.
            sigma: scalar or [B, 1] noise std of the step.
        Returns:
            [B, D] the shift, in x0_hat's dtype.
        """
        with torch.enable_grad():
            z = x0_hat.detach().double().requires_grad_(True)
            (g,) = torch.autograd.grad(self.violation_fn(z, y.double()).sum(), z)
        rms = g.pow(2).mean(dim=1, keepdim=True).sqrt()
        direction = g / rms.clamp_min(torch.finfo(g.dtype).tiny)  # rms == 0 only where g == 0: no move there
        move = (self.scale * sigma.double() * direction).clamp(-self.max_move, self.max_move)
        return move.to(x0_hat.dtype)
