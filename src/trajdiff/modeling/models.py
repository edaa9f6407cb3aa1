"""Model construction, training data tensors and the saved-model format shared by train, sample and solve."""

from __future__ import annotations

import hashlib
import inspect
import json
from pathlib import Path

import numpy as np
import torch

from trajdiff.dataset.generate import load_split
from trajdiff.diffusion.checkpoint import PACKAGE, load_checkpoint, resume_key, training_code_sha256
from trajdiff.diffusion.denoiser import build_denoiser
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.config import ModelParams
from trajdiff.infra.io import DataError, InputError, read_json, read_parquet
from trajdiff.problems import Normaliser, Problem
from trajdiff.problems.base import BOX_KEYS, X_KEYS

BOX_TOL = 1e-3  # how far (normalised units) a train solution may lie outside the clip box: solver tolerance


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


def load_normaliser(data_dir: Path, problem: Problem | None = None) -> Normaliser:
    """The generate stage's data_dir/normalisation.json.

    Raises:
        DataError: naming the file: missing, not JSON, lacking keys, non-finite or empty intervals, or (with
            `problem`) x / condition dimensions other than the problem's.
    """
    path = Path(data_dir) / "normalisation.json"
    d = read_json(path)
    missing = [k for k in X_KEYS if not isinstance(d, dict) or k not in d]
    if missing:
        raise DataError(f"{path}: lacks keys {missing}")
    try:
        norm = Normaliser.from_dict(d)
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: not a normaliser ({err})") from None
    x_dim, y_dim = (problem.x_dim, problem.cond_dim) if problem else (np.size(norm.x_lo), np.size(norm.y_lo))
    x_shapes = sorted({np.shape(getattr(norm, k)) for k in X_KEYS + BOX_KEYS if not k.startswith("y")})
    y_shapes = sorted({np.shape(norm.y_lo), np.shape(norm.y_hi)})
    if x_shapes != [(x_dim,)] or y_shapes != [(y_dim,)]:
        raise DataError(
            f"{path}: x / condition bounds of shapes {x_shapes} / {y_shapes}, expected ({x_dim},) / ({y_dim},)"
            + (f" ({problem.name} with these options)" if problem else "")
        )
    lo_hi = [(norm.x_lo, norm.x_hi), (norm.y_lo, norm.y_hi), (norm.box_lo, norm.box_hi)]
    if not all(np.isfinite(lo).all() and np.isfinite(hi).all() and (lo < hi).all() for lo, hi in lo_hi):
        raise DataError(f"{path}: every bound must be finite, with lo < hi")
    return norm


def split_tensors(
    problem: Problem, norm: Normaliser, data_dir: Path, split: str, *, near_best: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(x normalised and clipped to the box [M, D], y in [0, 1] [M, d_y]) float32 tensors of one split's solutions
    (near_best: only those near their instance's best objective, generate.load_split).

    The box is norm.unit_bounds(): [-1, 1] for the box normaliser, the physical box's image for the standard one.
    The train split must have solutions, all inside the box (to BOX_TOL); val solutions are clipped.
    Raises:
        DataError: no train solutions, or a train solution outside the box, naming the file and problem_id.
    """
    x, p, ids = load_split(problem, data_dir, split, near_best=near_best)
    z, (z_lo, z_hi) = norm.x_to_unit(x), norm.unit_bounds()
    if split == "train":
        if not len(x):
            raise DataError(f"{Path(data_dir) / 'solutions.parquet'}: no train solutions")
        out = np.maximum(z_lo - z, z - z_hi)  # how far outside the box, per component
        row, col = np.unravel_index(np.argmax(out), out.shape)
        if out[row, col] > BOX_TOL:
            raise DataError(
                f"{Path(data_dir) / 'solutions.parquet'}: train solution of problem_id {ids[row]} lies outside the "
                f"box of normalisation.json at component {col} (x = {x[row, col]:.4g}, box "
                f"[{norm.box_lo[col]:.4g}, {norm.box_hi[col]:.4g}]; {int((out.max(1) > BOX_TOL).sum())} such rows)"
            )
    xu = np.clip(z, z_lo, z_hi)
    yu = norm.y_to_unit(problem.condition_features(p))
    return torch.as_tensor(xu, dtype=torch.float32), torch.as_tensor(yu, dtype=torch.float32)


def load_mu_curve(gt_dir: Path) -> torch.Tensor:
    """mu_GT[t] of the gt_violation stage, [K] float32."""
    return torch.as_tensor(read_parquet(Path(gt_dir) / "curve.parquet")["mean"].to_numpy().copy(), dtype=torch.float32)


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


class IncompatibleModelError(InputError):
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
        UnsafeModelFileError: not a weights-only file.  IncompatibleModelError: written for another problem, or
            weights that do not fit the network its config describes.
    """
    state = load_checkpoint(path, map_location=device, mmap=torch.device(device).type == "cpu")
    check_model_file(state, problem, path)
    # Built on the meta device (no memory, no random init: the file's weights replace every tensor), then the
    # loaded tensors are assigned, not copied: a cold `trajdiff solve` call saves the initialisation (~10 ms).
    with torch.device("meta"):
        model = build_model(problem, ModelParams(**state["config"]["model"]))
    try:
        model.load_state_dict(state["ema"] if use_ema else state["model"], assign=True)
    except RuntimeError as err:  # missing, unexpected or misshapen tensors: the line after torch's header names them
        why = (str(err).strip().splitlines()[1:2] or [str(err)])[0].strip()
        why = why if len(why) <= 200 else why[:200] + " ..."  # another denoiser kind misses every key
        raise IncompatibleModelError(f"{path}: its weights do not fit the network of its config ({why})") from None
    left = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:  # a code error, not the file's: build_model made a tensor no state dict holds (a non-persistent buffer)
        raise RuntimeError(f"build_model's network has tensors no model file can hold: {left[:3]}")
    model.to(device).eval()
    schedule = DDPMSchedule(n_steps=state["config"]["model"]["diffusion_steps"]).to(device)
    return model, schedule, Normaliser.from_dict(state["normaliser"]), state["config"]
