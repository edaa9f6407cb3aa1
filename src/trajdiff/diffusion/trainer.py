"""Training of the denoiser: a Trainer (Adam, grad clipping, EMA, validation, atomic bit-identical resume)."""

from __future__ import annotations

import copy
import logging
import math
import os
import time
from dataclasses import dataclass, field

import torch

from trajdiff.diffusion.checkpoint import load_checkpoint, save_checkpoint
from trajdiff.diffusion.denoiser import EMA
from trajdiff.diffusion.diagnostics import BUCKET_EDGES, bucket_sums, diag_row, gradient_norms
from trajdiff.diffusion.losses import HybridLoss
from trajdiff.diffusion.precision import AutocastModel, grad_scaler

LOG_KEYS = ("loss", "l_diff", "l_vio", "ratio_mean", "floor_frac", "x0_ratio_mean")
VAL_SEED = 1234  # fixed generator seed of the validation loss
logger = logging.getLogger(__name__)


def epoch_permutation(n, seed, epoch):
    """Batch order of one epoch, a function of (seed, epoch) only, so a resumed run replays it exactly."""
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch + 1))


@torch.no_grad()
def validation_losses(model, loss: HybridLoss, x, y, *, batch_size, precision="fp32"):
    """Validation losses with a fixed generator (same t, eps, mask and z every call): dict of floats."""
    gen, tot, n = torch.Generator().manual_seed(VAL_SEED), dict.fromkeys(LOG_KEYS, 0.0), len(x)
    was_training = model.training
    model.eval()
    net = AutocastModel(model, precision, x.device)
    for i in range(0, n, batch_size):
        out = loss(net, x[i : i + batch_size], y[i : i + batch_size], generator=gen)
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


@dataclass
class TrainData:
    """Normalised training (and optional validation) tensors: x [n, D] in [-1, 1], y [n, d_y] in [0, 1]."""

    x_train: torch.Tensor
    y_train: torch.Tensor
    x_val: torch.Tensor | None = None
    y_val: torch.Tensor | None = None

    @property
    def has_val(self) -> bool:
        return self.x_val is not None and len(self.x_val) > 0

    def to(self, device) -> TrainData:
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return TrainData(move(self.x_train), move(self.y_train), move(self.x_val), move(self.y_val))


@dataclass
class TrainState:
    """The Trainer's counters and logs (checkpointed as a plain dict)."""

    seed: int
    batch_size: int
    n_train: int
    step: int = 0
    epoch: int = 0
    batch: int = 0
    wall: float = 0.0
    history: list = field(default_factory=list)  # one dict of window means per log_every steps
    val_history: list = field(default_factory=list)  # one dict (raw and EMA losses) per validation
    acc: dict = field(default_factory=lambda: dict.fromkeys(LOG_KEYS + ("grad_norm",), 0.0))
    acc_n: int = 0
    diag_history: list = field(default_factory=list)  # one diagnostics.diag_row per diag_every steps
    diag_acc: list = field(default_factory=list)  # flattened bucket_sums since the last diagnostic row ([]: none)


class Trainer:
    """Trains a denoiser with a HybridLoss; resumable and deterministic.

    Each epoch visits floor(n / batch_size) batches (one batch of n if n < batch_size) in the order
    epoch_permutation(n, seed, epoch); all loss randomness comes from one torch.Generator seeded with `seed`,
    whose state is checkpointed, so a run resumed from a checkpoint ends with bit-identical weights.
    Fused Adam (lr following lr_at), gradient-norm clipping (grad_clip, None = off), an EMA update every step.

    Args:
        model: the denoiser, trained in place (its final weights are the raw, not the EMA, weights).
        schedule: DDPMSchedule.  loss: HybridLoss.  data: TrainData.
        params: config.TrainParams (epochs, batch_size, lr, lr_schedule, warmup_steps, lr_min_ratio, grad_clip,
            precision, ema_decay, log_every, val_every, checkpoint_every_epochs); any object with those fields.
        seed: the generator seed of batches and loss draws.  device: where the tensors live.
        checkpoint_path: resume from it if it exists; written atomically every `checkpoint_every_epochs` epochs,
            every `checkpoint_every_steps` steps (None: off), after the last epoch and when stopped by max_steps.
            Holds model, EMA, optimizer, generator, scaler, TrainState and `extra_state` (the caller's dict).
        diag_every: with a violation term, every `diag_every` steps a diagnostic row (diffusion.diagnostics): per
            bucket of t the window's mean V / mu_GT and mu_GT, and the current batch's gradient norms of the term
            and of L_diff; 0 = off. Its extra backward passes use the step's graph and draw nothing, so the
            weights are bit-identical with it on or off. The buckets: diagnostics.BUCKET_EDGES.
    """

    def __init__(
        self,
        model,
        schedule,
        loss: HybridLoss,
        data: TrainData,
        params,
        *,
        seed: int,
        device="cpu",
        checkpoint_path=None,
        checkpoint_every_steps: int | None = None,
        extra_state: dict | None = None,
        diag_every: int = 0,
    ):
        self.model, self.schedule, self.p, self.device = model.to(device), schedule.to(device), params, device
        self.loss, self.data = loss.to(device), data.to(device)
        self.net = AutocastModel(model, params.precision, device)
        self.scaler = grad_scaler(params.precision, device)
        # fused: one kernel for all tensors (0.88-0.94x the per-tensor loop's step on 2 CPUs,
        # benchmarks/optimizer_step.py); the same update up to rounding
        self.opt = torch.optim.Adam(model.parameters(), lr=params.lr, fused=True)
        self.ema = EMA(model, decay=params.ema_decay)
        self.gen = torch.Generator().manual_seed(seed)
        n = len(data.x_train)
        self.per_epoch, self.bs = max(1, n // params.batch_size), min(params.batch_size, n)
        self.total_steps = params.epochs * self.per_epoch
        self.state = TrainState(seed=seed, batch_size=params.batch_size, n_train=n)
        self.checkpoint_path, self.checkpoint_every_steps = checkpoint_path, checkpoint_every_steps
        self.extra_state = extra_state
        self._ema_model = None
        self.diag_every, self.diag_edges = (diag_every if loss.constrained else 0), BUCKET_EDGES
        if checkpoint_path is not None and os.path.exists(checkpoint_path):
            self.load(checkpoint_path)

    # ---- one optimiser step ---------------------------------------------------------------------
    def step(self, idx: torch.Tensor) -> list[float]:
        """One Adam step on the rows idx; returns [LOG_KEYS..., grad_norm] as floats (one device sync).

        With diag_every, the step's per-bucket sums join the same sync, and on every diag_every-th step the two loss
        parts' gradient norms are taken on this batch's graph before its backward (_diagnose).
        Raises:
            FloatingPointError: non-finite loss or gradient norm (the step number in the message).
        """
        st, opt, track = self.state, self.opt, self.diag_every > 0
        out = self.loss(self.net, self.data.x_train[idx], self.data.y_train[idx], generator=self.gen, rows=track)
        self._set_lr()
        opt.zero_grad(set_to_none=True)
        grads = self._diagnose(out) if track and (st.step + 1) % self.diag_every == 0 else None
        self.scaler.scale(out["loss"]).backward()
        self.scaler.unscale_(opt)
        clip = self.p.grad_clip if self.p.grad_clip else math.inf
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip)
        logged = torch.stack([out[k].detach() for k in LOG_KEYS] + [gnorm.detach()])
        if track:  # float(): exact for bf16 / fp16 values, so the logged floats are those of the plain stack
            sums = bucket_sums(out["rows"], self.loss.opts.mu_floor, self.diag_edges)
            logged = torch.cat([logged.float(), sums.flatten()])
        values = logged.tolist()
        vals, sums = values[: len(LOG_KEYS) + 1], values[len(LOG_KEYS) + 1 :]
        # fp16: an overflowing gradient is the scaler's business (it skips the step and backs off)
        if not all(math.isfinite(v) for v in (vals[:-1] if self.scaler.is_enabled() else vals)):
            raise FloatingPointError(
                f"non-finite loss or gradient at step {st.step + 1}: {dict(zip(LOG_KEYS + ('grad_norm',), vals))}"
            )
        self.scaler.step(opt)
        self.scaler.update()
        self.ema.update(self.model)
        st.step += 1
        st.batch += 1
        for k, v in zip(st.acc, vals):
            st.acc[k] += v
        st.acc_n += 1
        if track:
            self._accumulate_diag(sums, grads)
        return vals

    def _set_lr(self) -> None:
        for group in self.opt.param_groups:
            group["lr"] = lr_at(
                self.state.step,
                self.total_steps,
                lr=self.p.lr,
                schedule=self.p.lr_schedule,
                warmup_steps=self.p.warmup_steps,
                lr_min_ratio=self.p.lr_min_ratio,
            )

    def _diagnose(self, out: dict) -> dict:
        """gradient_norms of this batch's term and L_diff (unscaled, the graph kept for the step's backward)."""
        return gradient_norms(out["rows"], self.model.parameters(), self.diag_edges)

    def _accumulate_diag(self, sums: list[float], grads: dict | None) -> None:
        """Add a step's bucket sums to the window; with grads (a diagnostic step) close the window into a row."""
        st = self.state
        st.diag_acc = [a + b for a, b in zip(st.diag_acc, sums)] if st.diag_acc else list(sums)
        if grads is not None:
            st.diag_history.append(diag_row(st.step, st.diag_acc, grads, self.diag_edges))
            st.diag_acc = []

    def _log_window(self) -> dict:
        st = self.state
        avg = {k: v / st.acc_n for k, v in st.acc.items()}
        st.history.append({"step": st.step, "epoch": st.epoch, **avg})
        st.acc, st.acc_n = dict.fromkeys(st.acc, 0.0), 0
        return avg

    # ---- validation, state --------------------------------------------------------------------------
    def ema_model(self):
        """A copy of the model holding the EMA weights."""
        self._ema_model = self._ema_model or copy.deepcopy(self.model)
        self.ema.copy_to(self._ema_model)
        return self._ema_model

    def validate(self) -> dict:
        """Validation losses (fixed generator) of the raw and the EMA weights: {"raw": .., "ema": ..}."""
        kw = dict(batch_size=self.p.batch_size, precision=self.p.precision)
        d = self.data
        return {
            "raw": validation_losses(self.model, self.loss, d.x_val, d.y_val, **kw),
            "ema": validation_losses(self.ema_model(), self.loss, d.x_val, d.y_val, **kw),
        }

    def state_dicts(self) -> tuple[dict, dict]:
        """(final raw weights, EMA weights) as model state dicts."""
        return self.model.state_dict(), self.ema_model().state_dict()

    def save(self, path) -> None:
        st = self.state
        save_checkpoint(
            path,
            dict(
                model=self.model.state_dict(),
                ema=self.ema.state_dict(),
                optimizer=self.opt.state_dict(),
                generator=self.gen.get_state(),
                scaler=self.scaler.state_dict() if self.scaler.is_enabled() else None,
                state=vars(st).copy(),
                extra_state=self.extra_state,
            ),
        )

    def load(self, path) -> None:
        """Resume from a checkpoint of this run (same seed, batch size and data size, else ValueError)."""
        ck = load_checkpoint(path, map_location=self.device)
        for k in ("seed", "batch_size", "n_train"):
            if ck["state"][k] != getattr(self.state, k):
                raise ValueError(f"checkpoint {path} has {k}={ck['state'][k]}, this run {getattr(self.state, k)}")
        self.model.load_state_dict(ck["model"])
        self.ema.load_state_dict(ck["ema"])
        self.opt.load_state_dict(ck["optimizer"])
        self.gen.set_state(ck["generator"])
        if ck.get("scaler"):
            self.scaler.load_state_dict(ck["scaler"])
        self.state = TrainState(**ck["state"])
        logger.info("resuming from %s at step %d (epoch %d)", path, self.state.step, self.state.epoch)

    def _checkpoint(self, t_start: float, wall0: float) -> None:
        self.state.wall = wall0 + time.time() - t_start
        if self.checkpoint_path is not None:
            self.save(self.checkpoint_path)

    # ---- the loop -------------------------------------------------------------------------------------------
    def fit(self, *, max_steps: int | None = None, on_log=None, progress: bool = True) -> dict:
        """Train to `epochs` (or stop after `max_steps` total steps, checkpointed, completed=False).

        Every `log_every` steps on_log(step, averages) gets the window means of LOG_KEYS (+ grad_norm); after
        every `val_every` epochs (and the last) the raw and EMA validation losses are recorded.
        Returns:
            dict: steps, epochs, completed, final (last window means), val (last validation), wall_time_s,
            optimizer_lr (of the last step), history, val_history, diag_history (empty when diagnostics are off).
        """
        st, p = self.state, self.p
        t_start, wall0 = time.time(), st.wall
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=self.total_steps, initial=st.step, desc="train", leave=False)
        completed = True
        self.model.train()
        try:
            while st.epoch < p.epochs and completed:
                completed = self._run_epoch(max_steps, on_log, bar, t_start, wall0)
                if completed:
                    self._end_epoch(t_start, wall0)
            if not completed:
                self._checkpoint(t_start, wall0)
        finally:
            if bar is not None:
                bar.close()
        return self._summary(completed, wall0 + time.time() - t_start)

    def _run_epoch(self, max_steps, on_log, bar, t_start, wall0) -> bool:
        st, p = self.state, self.p
        perm = epoch_permutation(st.n_train, st.seed, st.epoch).to(self.device)
        while st.batch < self.per_epoch:
            if max_steps is not None and st.step >= max_steps:
                return False
            self.step(perm[st.batch * self.bs : (st.batch + 1) * self.bs])
            if bar is not None:
                bar.update(1)
            if p.log_every and st.step % p.log_every == 0:
                avg = self._log_window()
                if bar is not None:
                    bar.set_postfix(loss=f"{avg['loss']:.4f}", l_diff=f"{avg['l_diff']:.4f}")
                if on_log is not None:
                    on_log(st.step, avg)
            if self.checkpoint_every_steps and st.step % self.checkpoint_every_steps == 0:
                self._checkpoint(t_start, wall0)
        return True

    def _end_epoch(self, t_start, wall0) -> None:
        st, p = self.state, self.p
        st.epoch += 1
        st.batch = 0
        last = st.epoch == p.epochs
        if self.data.has_val and (last or st.epoch % p.val_every == 0):
            st.val_history.append({"epoch": st.epoch, "step": st.step, **self.validate()})
        if last or st.epoch % p.checkpoint_every_epochs == 0:
            self._checkpoint(t_start, wall0)
        else:
            st.wall = wall0 + time.time() - t_start

    def _summary(self, completed: bool, wall: float) -> dict:
        st = self.state
        if st.acc_n:
            final = {k: v / st.acc_n for k, v in st.acc.items()}
        else:
            final = {k: v for k, v in st.history[-1].items() if k not in ("step", "epoch")} if st.history else {}
        return dict(
            steps=st.step,
            epochs=st.epoch,
            completed=completed,
            final=final,
            val=({k: st.val_history[-1][k] for k in ("raw", "ema")} if st.val_history else None),
            wall_time_s=wall,
            optimizer_lr=self.opt.param_groups[0]["lr"],
            history=list(st.history),
            val_history=list(st.val_history),
            diag_history=list(st.diag_history),
        )
