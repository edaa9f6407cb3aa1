"""Model construction, training data tensors and the saved-model format shared by train, sample and solve."""

from __future__ import annotations

import hashlib
import inspect
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from .config import ModelParams
from .diffusion.checkpoint import PACKAGE, load_checkpoint, resume_key, training_code_sha256
from .diffusion.denoiser import build_denoiser
from .diffusion.schedule import DDPMSchedule
from .generate import load_split
from .problems import Normaliser, Problem


def build_model(problem: Problem, model: ModelParams) -> torch.nn.Module:
    """The denoiser the params describe (U-Net or residual MLP), for this problem's x and y."""
    common = dict(
        x_dim=problem.x_dim,
        n_steps=problem.n_steps,
        channels=problem.n_channels,
        cond_dim=problem.cond_dim,
        cond_hidden=tuple(model.cond_hidden),
        null_token=model.null_token,
    )
    if model.denoiser == "unet":
        return build_denoiser(kind="unet", base_width=model.base_width, mults=tuple(model.mults), **common)
    return build_denoiser(kind="mlp", width=model.mlp_width, n_blocks=model.mlp_blocks, **common)


def load_normaliser(data_dir: Path) -> Normaliser:
    return Normaliser.from_dict(json.loads((Path(data_dir) / "normalisation.json").read_text()))


def split_tensors(problem: Problem, norm: Normaliser, data_dir: Path, split: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(x normalised and clipped to the box [M, D], y in [0, 1] [M, d_y]) float32 tensors of one split's solutions.

    The box is norm.unit_bounds(): [-1, 1] for the box normaliser, the physical box's image for the standard one.
    """
    x, p, _ = load_split(problem, data_dir, split)
    xu = np.clip(norm.x_to_unit(x), *norm.unit_bounds())
    yu = norm.y_to_unit(problem.condition_features(p))
    return torch.as_tensor(xu, dtype=torch.float32), torch.as_tensor(yu, dtype=torch.float32)


def load_mu_curve(gt_dir: Path) -> torch.Tensor:
    """mu_GT[t] of the gt_violation stage, [K] float32."""
    return torch.as_tensor(
        pd.read_parquet(Path(gt_dir) / "curve.parquet")["mean"].to_numpy().copy(), dtype=torch.float32
    )


def config_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def training_resume_key(*, problem: Problem, config: dict, tensors, curve=None) -> dict[str, str]:
    """The train stage's resume key: hashes of its configuration, data tensors, curve file and training code.

    Args:
        problem: the problem (a plugin problem's module outside the package counts as training code).
        config: the run's configuration (the model file's "config").
        tensors: (x_train, y_train, x_val, y_val).  curve: the curve file the loss reads, or None.
    Returns:
        diffusion.checkpoint.resume_key()'s dict.
    """
    src = inspect.getsourcefile(type(problem))
    extra = [src] if src and not Path(src).resolve().is_relative_to(PACKAGE) else []
    return resume_key(params=config_hash(config), data=tensors, curve=curve, code=training_code_sha256(extra))


class IncompatibleModelError(ValueError):
    """A model file that does not fit the problem it is asked to sample (another problem, size or format)."""


def check_model_file(state: dict, problem: Problem, path) -> None:
    """Refuse, naming the file and the mismatch, a model file written for another problem or problem size.

    Raises:
        IncompatibleModelError: keys missing, another problem name, other problem options (n_steps, ...), or
            a normaliser whose dimension is not this problem's x / condition dimension.
    """
    missing = [k for k in ("config", "normaliser", "model", "ema") if k not in state]
    if missing:
        raise IncompatibleModelError(f"{path}: not a train-stage model file (lacks {missing})")
    config, norm = state["config"], state["normaliser"]
    if config.get("problem") != problem.name:
        raise IncompatibleModelError(f"{path}: trained for problem {config.get('problem')!r}, not {problem.name!r}")
    saved = {k: v for k, v in (config.get("problem_options") or {}).items() if k != "implementation"}
    ours = {k: v for k, v in problem.options().items() if k in saved}
    if {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in saved.items()} != {
        k: tuple(v) if isinstance(v, list | tuple) else v for k, v in ours.items()
    }:
        raise IncompatibleModelError(f"{path}: trained with problem options {saved}, this problem has {ours}")
    if len(norm["x_lo"]) != problem.x_dim or len(norm["y_lo"]) != problem.cond_dim:
        raise IncompatibleModelError(
            f"{path}: x / condition dimensions {len(norm['x_lo'])} / {len(norm['y_lo'])}, "
            f"this problem has {problem.x_dim} / {problem.cond_dim}"
        )


def load_trained(path: Path, problem: Problem, *, use_ema: bool, device="cpu"):
    """(model in eval mode, schedule, normaliser, saved config) from a train-stage model file.

    Raises:
        UnsafeModelFileError: not a weights-only file.  IncompatibleModelError: written for another problem.
    """
    state = load_checkpoint(path, map_location=device)
    check_model_file(state, problem, path)
    model = build_model(problem, ModelParams(**state["config"]["model"]))
    model.load_state_dict(state["ema"] if use_ema else state["model"])
    model.to(device).eval()
    schedule = DDPMSchedule(n_steps=state["config"]["model"]["diffusion_steps"]).to(device)
    return model, schedule, Normaliser.from_dict(state["normaliser"]), state["config"]
