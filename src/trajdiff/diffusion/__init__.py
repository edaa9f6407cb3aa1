"""Diffusion-model core: cosine DDPM schedule, denoisers, the constraint-aligned hybrid loss, sampling, training."""
from .denoiser import EMA, ResMLP, UNet1D, build_denoiser, count_parameters
from .losses import cfg_combine, hybrid_loss
from .sampling import guided_output, sample
from .schedule import DDPMSchedule, cosine_beta_schedule
from .train import evaluate, load_checkpoint, save_checkpoint, train_denoiser

__all__ = ["DDPMSchedule", "cosine_beta_schedule", "UNet1D", "ResMLP", "build_denoiser", "EMA", "count_parameters",
           "hybrid_loss", "cfg_combine", "sample", "guided_output", "train_denoiser", "evaluate", "save_checkpoint",
           "load_checkpoint"]
