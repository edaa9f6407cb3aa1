"""Diffusion-model core: cosine DDPM schedule, denoisers, the constraint-aligned hybrid loss, sampling, training."""

from .checkpoint import load_checkpoint, save_checkpoint
from .denoiser import EMA, ResMLP, UNet1D, build_denoiser, count_parameters
from .losses import HybridLoss, cfg_combine, hybrid_loss
from .sampling import guided_output, sample
from .schedule import DDPMSchedule, cosine_beta_schedule
from .train import TrainData, Trainer, validation_losses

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
