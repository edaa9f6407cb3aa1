"""Diffusion-model core: cosine DDPM schedule, denoisers, the constraint-aligned hybrid loss, sampling, training."""

from trajdiff.diffusion.checkpoint import load_checkpoint, save_checkpoint
from trajdiff.diffusion.denoiser import EMA, ResMLP, UNet1D, build_denoiser, count_parameters
from trajdiff.diffusion.losses import HybridLoss, cfg_combine, hybrid_loss
from trajdiff.diffusion.sampling import guided_output, sample
from trajdiff.diffusion.schedule import DDPMSchedule, cosine_beta_schedule
from trajdiff.diffusion.trainer import TrainData, Trainer, validation_losses

__all__ = [
    "DDPMSchedule",
    "cosine_beta_schedule",
    "UNet1D",
    "ResMLP",
    "build_denoiser",
    "EMA",
    "count_parameters",
    "HybridLoss",
    "hybrid_loss",
    "cfg_combine",
    "sample",
    "guided_output",
    "Trainer",
    "TrainData",
    "validation_losses",
    "save_checkpoint",
    "load_checkpoint",
]
