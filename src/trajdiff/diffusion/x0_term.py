"""The x0-estimate term L = L_diff + lam * mean_k[ w(k) V(clip(x^0_k), y) / s ] (issue 26 item 3, beyond the paper)."""

from dataclasses import dataclass, fields

import torch

from trajdiff.diffusion.schedule import clip_box

X0_WEIGHTS = ("alpha_bar", "snr", "none")
X0_SCALES = ("mu_gt0", "one")


@dataclass(frozen=True)
class X0TermOptions:
    """Options of the x0-estimate term (config.X0TermParams holds the same keys).

    Where the paper's term takes V of the one-step reverse sample x~_{k-1} (as noisy as x_k itself at k >= 10, so
    V / mu_GT ~ 1 there), this one takes V of the model's clean estimate x^0_k (schedule.predict_x0, paper Eq.
    forward sample solved for x0, from eps^ or v^), clipped to the box, as physics-informed diffusion models put a
    residual on the mean estimate of x0 (Bastek, Sun & Kochmann, arXiv 2403.14404).

    lam: lambda of the term; its scale is not the paper's lambda: with s = mu_GT(0), w V(x^0) / s is ~10^2 on the
        two-car, and in a small two-car run (500 steps) the term's gradient norm was 0.8-1.7 x L_diff's at
        lam = 1e-3 (the paper's term at lam = 0.1: 0.13-0.16; at lam = 0.1 this one's was ~20, and L_diff rose).
        The default 3e-4 was chosen on val as the one lam that improves both problems (docs/decisions.md#x0-term).
    weight: w(k), how much x^0_k is trusted: "alpha_bar" (abar_k), "snr" (min(abar_k / (1 - abar_k), snr_max) /
        snr_max, in [0, 1]) or "none" (1).  snr_max: the SNR's cap.
    k_max: the term only on rows with 0-based step t <= k_max (None: every step), averaged over those rows.
    scale: s, the normaliser: "mu_gt0" = max(mu_GT(0), mu_floor), the ground-truth curve at the first step (the
        violation the finest noise level already costs: a per-problem unit, mu_GT(0) and the curve's mean differ by
        about the same factor on both problems; the noise-free data's mean V is ~0 and cannot divide), or "one"
        (raw V).  mu_floor: floor of s.
    """

    lam: float = 3e-4
    weight: str = "alpha_bar"
    snr_max: float = 5.0
    k_max: int | None = None
    scale: str = "mu_gt0"
    mu_floor: float = 1e-3

    def __post_init__(self):
        if self.weight not in X0_WEIGHTS:
            raise ValueError(f"unknown x0-term weight {self.weight!r}; expected one of {X0_WEIGHTS}")
        if self.scale not in X0_SCALES:
            raise ValueError(f"unknown x0-term scale {self.scale!r}; expected one of {X0_SCALES}")
        if not self.snr_max > 0 or not self.mu_floor > 0 or self.lam < 0:
            raise ValueError(f"x0 term: need snr_max > 0, mu_floor > 0, lam >= 0, got {self}")
        if self.k_max is not None and self.k_max < 0:
            raise ValueError(f"x0 term: k_max must be >= 0 or None, got {self.k_max}")

    @property
    def needs_curve(self) -> bool:
        """Whether the term reads the ground-truth curve mu_GT (scale "mu_gt0")."""
        return self.scale == "mu_gt0"

    @classmethod
    def of(cls, **options) -> "X0TermOptions":
        """From keyword options, naming any unknown one (ValueError)."""
        allowed = [f.name for f in fields(cls)]
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ValueError(f"unknown x0-term options {unknown}; allowed: {allowed}")
        return cls(**options)


def x0_weight(schedule, t, opts: X0TermOptions) -> torch.Tensor:
    """w(k) of each row: abar_t, min(SNR_t, snr_max) / snr_max with SNR_t = abar_t / (1 - abar_t), or 1.

    Args:
        schedule: DDPMSchedule.  t: [n] long 0-based steps.
    Returns:
        [n] float32 (no gradient).
    """
    abar = schedule.alpha_bars[t]
    if opts.weight == "alpha_bar":
        return abar
    if opts.weight == "snr":
        return (abar / (1.0 - abar)).clamp_max(opts.snr_max) / opts.snr_max
    return torch.ones_like(abar)


def x0_scale(mu_curve, opts: X0TermOptions, like: torch.Tensor) -> torch.Tensor:
    """s before its floor: mu_GT(0) of the [K] curve (scale "mu_gt0"), or 1 ("one"); a 0-d tensor like `like`."""
    if opts.scale == "one":
        return like.new_ones(())
    return torch.as_tensor(mu_curve[0], dtype=like.dtype, device=like.device)


def x0_selection(fp, opts: X0TermOptions) -> torch.Tensor:
    """[B] bool: the rows the term sees, those whose condition was kept and (with k_max) whose t <= k_max."""
    keep = ~fp.drop
    return keep if opts.k_max is None else keep & (fp.t <= opts.k_max)


def x0_rows(schedule, fp, keep, *, violation_fn, mu_curve, opts: X0TermOptions, prediction, clip):
    """w(k) V(clip(x^0)) / max(s, mu_floor) of the rows `keep` (x0_selection).

    x^0 = predict_x0(x_t, t, out) (eps: (x_t - sqrt(1 - abar) eps^) / sqrt(abar); v: sqrt(abar) x_t -
    sqrt(1 - abar) v^), from the conditional output `out` of the L_diff pass (no extra model pass, no draws).
    Args:
        fp: losses.ForwardPass of the batch.  keep: [B] bool, the selected rows.
        violation_fn, mu_curve, prediction, clip: as losses.hybrid_loss.
    Returns:
        dict of [n] tensors over the n selected rows: t_kept, v (raw V(clip(x^0)), differentiable), mu (s
        unfloored, repeated; no gradient), ratio = w * v / max(s, mu_floor) (differentiable: the row's share of the
        term before lam / n, what diagnostics.gradient_norms takes as the term's rows).
    """
    t = fp.t[keep]
    x0_hat = clip_box(schedule.predict_x0(fp.x_t[keep], t, fp.out[keep], prediction), clip)
    v = violation_fn(x0_hat, fp.y[keep])
    s, w = x0_scale(mu_curve, opts, v), x0_weight(schedule, t, opts).to(v.dtype)
    return dict(t_kept=t, v=v, mu=s.expand_as(v), ratio=w * v / s.clamp_min(opts.mu_floor))


def x0_term_rows(model, schedule, fp, generator, **term_fns) -> dict | None:
    """The selected rows of lam * mean_selected(w V(clip(x^0)) / s) (x0_rows), or None when no row is selected;
    no draws, no model pass (losses.hybrid_loss adds the term).

    The mean is over the selected rows (x0_selection: condition kept, t <= k_max), so the term's total weight is
    lam whatever k_max is (fewer rows: a noisier term, not a weaker one). term_fns: violation_fn, mu_curve, opts,
    prediction, clip (x0_rows).  model, generator: unused (the signature of the paper term's rows).
    """
    keep = x0_selection(fp, term_fns["opts"])
    if not bool(keep.any()):
        return None
    return x0_rows(schedule, fp, keep, **term_fns)
