"""The train stage's HybridLoss for the benchmarks and probes (stages/train.py builds the same one)."""

from pathlib import Path

from trajdiff.diffusion.losses import HybridLoss
from trajdiff.models import load_mu_curve


def stage_loss(problem, norm, schedule, x_train, *, prediction: str, p_uncond: float, term, gt_dir: Path) -> HybridLoss:
    """HybridLoss as stages/train.py makes it: the constraint term (or None: vanilla), V in the model's box,
    mu_GT's curve from gt_dir, one-step samples clipped to the box of the training data."""
    return HybridLoss.from_params(
        schedule,
        prediction=prediction,
        p_uncond=p_uncond,
        term=term,
        violation_fn=problem.model_violation(norm) if term is not None else None,
        mu_curve=load_mu_curve(gt_dir) if term is not None else None,
        clip=norm.unit_bounds(x_train),
    )
