"""Training loop for the denoiser: Adam, grad clipping, EMA, validation, atomic resumable checkpoints."""
import copy
import math
import os
import pickle
import time
import warnings
from pathlib import Path

import torch

from .denoiser import EMA
from .losses import hybrid_loss
from .precision import AutocastModel, grad_scaler

LOG_KEYS = ("loss", "l_diff", "l_vio", "ratio_mean", "floor_frac")
VAL_SEED = 1234  # fixed generator seed of the validation loss


def save_checkpoint(path, state):
    """torch.save to a temporary file next to `path`, then os.replace: a reader never sees a partial file."""
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(state, tmp)
    os.replace(tmp, path)


class UnsafeModelFileError(ValueError):
    """A checkpoint or model file holds more than dicts, lists, numbers and tensors (it could run code)."""


def load_checkpoint(path, *, map_location="cpu"):
    """Load a checkpoint or model file with torch's weights-only unpickler.

    Our files hold only dicts, lists, strings, numbers and tensors, so nothing in them may execute code
    when loaded; a file that needs more (a crafted pickle, say) is refused, naming the file.
    Raises:
        UnsafeModelFileError: the file is not a weights-only torch file.
    """
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        raise UnsafeModelFileError(f"{path}: refused to load: not a weights-only torch file ({err})") from None


def discard_stale_checkpoint(path, config_hash: str) -> bool:
    """Keep `path` for resuming only if it loads and was written for `config_hash`; else delete it with a warning.

    Also removes the `<name>.tmp<pid>` files a kill during torch.save leaves behind.
    Returns:
        True when the checkpoint is kept (the run resumes from it).
    """
    path = Path(path)
    for tmp in path.parent.glob(f"{path.name}.tmp*"):
        tmp.unlink(missing_ok=True)
    if not path.exists():
        return False
    try:
        found = load_checkpoint(path).get("extra_state", {}).get("config_hash")
    except Exception as err:  # corrupt, truncated or unsafe: never block training on it
        warnings.warn(f"discarding unreadable checkpoint {path}: {err}", stacklevel=2)
        path.unlink()
        return False
    if found != config_hash:
        path.unlink()  # written for another configuration: start afresh
        return False
    return True


def epoch_permutation(n, seed, epoch):
    """Batch order of one epoch, a function of (seed, epoch) only, so a resumed run replays it exactly."""
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch + 1))


@torch.no_grad()
def evaluate(model, schedule, x, y, *, batch_size, violation_fn=None, mu_curve=None, loss_kwargs=None,
             precision="fp32"):
    """Validation losses with a fixed generator (same t, eps, mask and z every call): dict of floats."""
    gen, tot, n = torch.Generator().manual_seed(VAL_SEED), dict.fromkeys(LOG_KEYS, 0.0), len(x)
    was_training = model.training
    model.eval()
    net = AutocastModel(model, precision, x.device)
    for i in range(0, n, batch_size):
        out = hybrid_loss(net, schedule, x[i:i + batch_size], y[i:i + batch_size], generator=gen,
                          violation_fn=violation_fn, mu_curve=mu_curve, **(loss_kwargs or {}))
        w = min(batch_size, n - i) / n
        for k in LOG_KEYS:
            tot[k] += w * out[k].item()
    model.train(was_training)
    return tot


def lr_at(step, total, *, lr, schedule="constant", warmup_steps=0, lr_min_ratio=0.0):
    """Learning rate of optimizer step `step` (0-based) of `total`: linear warm-up, then constant or cosine.

    cosine: lr_min + (lr - lr_min) * (1 + cos(pi * s / S)) / 2 over the S = total - warmup steps after
    warm-up (Loshchilov & Hutter, 2017, SGDR without restarts), lr_min = lr_min_ratio * lr. A pure function
    of the step, so a resumed run follows the same curve.
    """
    if warmup_steps and step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    if schedule == "constant":
        return lr
    if schedule != "cosine":
        raise ValueError(f"lr schedule must be 'constant' or 'cosine', got {schedule!r}")
    span = max(total - warmup_steps, 1)
    frac = min(max(step - warmup_steps, 0) / span, 1.0)
    lr_min = lr_min_ratio * lr
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))


def train_denoiser(model, schedule, *, x_train, y_train, x_val=None, y_val=None, violation_fn=None, mu_curve=None,
                   loss_kwargs=None, epochs, batch_size, lr=8e-5, lr_schedule="constant", warmup_steps=0,
                   lr_min_ratio=0.0, grad_clip=1.0, ema_decay=0.995, seed, precision="fp32",
                   checkpoint_path=None, checkpoint_every=None, log_every=50, on_log=None, extra_state=None,
                   device="cpu", progress=True, max_steps=None, val_every=1, checkpoint_epochs=1):
    """Train `model` with hybrid_loss (vanilla when violation_fn is None); resumable and deterministic.

    Each epoch visits floor(n / batch_size) batches (one batch of n if n < batch_size) in the order
    epoch_permutation(n, seed, epoch); all loss randomness comes from one torch.Generator seeded with `seed`,
    whose state is checkpointed, so a run resumed from a checkpoint ends with bit-identical weights.
    Adam (lr, following lr_at with lr_schedule / warmup_steps / lr_min_ratio), gradient-norm clipping
    (grad_clip, None = off), EMA update every step. Every `log_every` steps
    on_log(step, averages) is called with the window means of LOG_KEYS (+ grad_norm). After every epoch the
    validation losses (fixed generator) of the raw and the EMA weights are recorded and a checkpoint written.

    Args:
        model: denoiser; trained in place (its final weights are the raw, not the EMA, weights).
        schedule: DDPMSchedule.  x_train, y_train: [n, D], [n, d_y] normalised.  x_val, y_val: optional.
        violation_fn, mu_curve, loss_kwargs: passed to hybrid_loss (loss_kwargs: prediction, p_uncond, lam, ...).
        checkpoint_path: resume from it if it exists; written atomically each epoch, every `checkpoint_every`
            steps, and when stopped by `max_steps`. Holds model, EMA, optimizer, generator, counters, history and
            `extra_state` (the caller's normalisation/config dict).
        max_steps: stop (checkpoint, return with completed=False) once this many total steps are done.
        val_every, checkpoint_epochs: validate / checkpoint after every this many epochs (and after the last).
        progress: tqdm bar with the loss.
        precision: "fp32", "bf16" (autocast, CPU or CUDA) or "fp16" (autocast + gradient scaler, CUDA only);
            only the network's forward runs in low precision (see AutocastModel).
    Returns:
        dict: steps, epochs, completed, final (last window means), val ({"raw": .., "ema": ..} of the last
        epoch), wall_time_s, optimizer_lr (the lr of the last step), history (list of logged dicts), val_history (one dict per epoch), ema (the EMA object).
    Raises:
        FloatingPointError: non-finite loss or gradient norm (the step number in the message); no checkpoint of
            the broken state is written.
    """
    loss_kwargs = dict(loss_kwargs or {})
    model.to(device)
    schedule.to(device)
    x_train, y_train = x_train.to(device), y_train.to(device)
    has_val = x_val is not None and len(x_val) > 0
    if has_val:
        x_val, y_val = x_val.to(device), y_val.to(device)
    if mu_curve is not None:
        mu_curve = torch.as_tensor(mu_curve, dtype=x_train.dtype).to(device)
    net = AutocastModel(model, precision, device)
    scaler = grad_scaler(precision, device)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    ema = EMA(model, decay=ema_decay)
    gen = torch.Generator().manual_seed(seed)
    n = len(x_train)
    per_epoch, bs = max(1, n // batch_size), min(batch_size, n)
    st = dict(step=0, epoch=0, batch=0, history=[], val_history=[], acc=dict.fromkeys(LOG_KEYS + ("grad_norm",), 0.0),
              acc_n=0, wall=0.0, seed=seed, batch_size=batch_size, n_train=n)

    if checkpoint_path is not None and os.path.exists(checkpoint_path):
        ck = load_checkpoint(checkpoint_path, map_location=device)
        for k in ("seed", "batch_size", "n_train"):
            if ck["state"][k] != st[k]:
                raise ValueError(f"checkpoint {checkpoint_path} has {k}={ck['state'][k]}, this run {st[k]}")
        model.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["generator"])
        if ck.get("scaler"):
            scaler.load_state_dict(ck["scaler"])
        st = ck["state"]

    def checkpoint():
        if checkpoint_path is not None:
            save_checkpoint(checkpoint_path, dict(model=model.state_dict(), ema=ema.state_dict(),
                                                  optimizer=opt.state_dict(), generator=gen.get_state(),
                                                  scaler=scaler.state_dict() if scaler.is_enabled() else None,
                                                  state=st, extra_state=extra_state))

    ema_model = None
    t_start, wall0 = time.time(), st["wall"]
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=epochs * per_epoch, initial=st["step"], desc="train", leave=False)
    completed = True
    model.train()
    try:
        while st["epoch"] < epochs:
            perm = epoch_permutation(n, seed, st["epoch"]).to(device)
            while st["batch"] < per_epoch:
                if max_steps is not None and st["step"] >= max_steps:
                    completed = False
                    break
                idx = perm[st["batch"] * bs:(st["batch"] + 1) * bs]
                out = hybrid_loss(net, schedule, x_train[idx], y_train[idx], generator=gen,
                                  violation_fn=violation_fn, mu_curve=mu_curve, **loss_kwargs)
                for group in opt.param_groups:
                    group["lr"] = lr_at(st["step"], epochs * per_epoch, lr=lr, schedule=lr_schedule,
                                        warmup_steps=warmup_steps, lr_min_ratio=lr_min_ratio)
                opt.zero_grad(set_to_none=True)
                scaler.scale(out["loss"]).backward()
                scaler.unscale_(opt)
                gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip if grad_clip else math.inf)
                vals = torch.stack([out[k].detach() for k in LOG_KEYS] + [gnorm.detach()]).tolist()  # one sync
                # fp16: an overflowing gradient is the scaler's business (it skips the step and backs off)
                if not all(math.isfinite(v) for v in (vals[:-1] if scaler.is_enabled() else vals)):
                    raise FloatingPointError(f"non-finite loss or gradient at step {st['step'] + 1}: "
                                             f"{dict(zip(LOG_KEYS + ('grad_norm',), vals))}")
                scaler.step(opt)
                scaler.update()
                ema.update(model)
                st["step"] += 1
                st["batch"] += 1
                for k, v in zip(st["acc"], vals):
                    st["acc"][k] += v
                st["acc_n"] += 1
                if bar is not None:
                    bar.update(1)
                if log_every and st["step"] % log_every == 0:
                    avg = {k: v / st["acc_n"] for k, v in st["acc"].items()}
                    st["history"].append({"step": st["step"], "epoch": st["epoch"], **avg})
                    st["acc"], st["acc_n"] = dict.fromkeys(st["acc"], 0.0), 0
                    if bar is not None:
                        bar.set_postfix(loss=f"{avg['loss']:.4f}", l_diff=f"{avg['l_diff']:.4f}")
                    if on_log is not None:
                        on_log(st["step"], avg)
                if checkpoint_every and st["step"] % checkpoint_every == 0:
                    st["wall"] = wall0 + time.time() - t_start
                    checkpoint()
            if not completed:
                break
            st["epoch"] += 1
            st["batch"] = 0
            last = st["epoch"] == epochs
            if has_val and (last or st["epoch"] % val_every == 0):
                ema_model = ema_model or copy.deepcopy(model)
                ema.copy_to(ema_model)
                kw = dict(batch_size=batch_size, violation_fn=violation_fn, mu_curve=mu_curve, loss_kwargs=loss_kwargs,
                          precision=precision)
                st["val_history"].append({"epoch": st["epoch"], "step": st["step"],
                                          "raw": evaluate(model, schedule, x_val, y_val, **kw),
                                          "ema": evaluate(ema_model, schedule, x_val, y_val, **kw)})
            st["wall"] = wall0 + time.time() - t_start
            if last or st["epoch"] % checkpoint_epochs == 0:
                checkpoint()
        if not completed:
            st["wall"] = wall0 + time.time() - t_start
            checkpoint()
    finally:
        if bar is not None:
            bar.close()

    final = ({k: v / st["acc_n"] for k, v in st["acc"].items()} if st["acc_n"]
             else {k: v for k, v in st["history"][-1].items() if k not in ("step", "epoch")} if st["history"] else {})
    return dict(steps=st["step"], epochs=st["epoch"], completed=completed, final=final,
                val=({k: st["val_history"][-1][k] for k in ("raw", "ema")} if st["val_history"] else None),
                wall_time_s=wall0 + time.time() - t_start, optimizer_lr=opt.param_groups[0]["lr"], history=list(st["history"]),
                val_history=list(st["val_history"]), ema=ema)
