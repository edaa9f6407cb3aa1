"""The paper's hybrid loss L = L_diff + lambda * mean_b[ V(x~_{k-1}, y) / mu_GT ] (vanilla DDPM loss when V is None)."""

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from trajdiff.diffusion.schedule import check_prediction, clip_box
from trajdiff.diffusion.x0_term import X0TermOptions, x0_term_rows

MU_MODES = ("curve", "per_sample")


def randn(shape, generator, device):
    """Standard normal draws from `generator` (on its device, so a CPU generator gives the same draws anywhere),
    moved to `device`."""
    return torch.randn(shape, generator=generator, device=generator.device).to(device)


def cfg_combine(out_c, out_u, scale, rescale=0.0):
    """Classifier-free guidance, paper Eq.: (w + 1) out_c - w out_u, optionally CFG-rescaled (Lin et al. 2024).

    With rescale phi > 0 the guided output's per-row std is matched to the conditional one's and mixed:
    phi * guided * std(out_c) / std(guided) + (1 - phi) * guided.

    Args:
        out_c, out_u: [B, D] conditional / unconditional model outputs.  scale: w.  rescale: phi in [0, 1].
    Returns:
        [B, D] guided output.
    """
    guided = (scale + 1.0) * out_c - scale * out_u
    if rescale > 0:
        ratio = out_c.std(dim=1, keepdim=True) / guided.std(dim=1, keepdim=True).clamp_min(1e-8)
        guided = rescale * guided * ratio + (1.0 - rescale) * guided
    return guided


@dataclass(frozen=True)
class ViolationTermOptions:
    """Options of the constraint-aligned term (config.ViolationTermParams holds the same keys, plus mu_lag here).

    lam: lambda of the hybrid loss.  mu_mode: "curve" (mu_GT[t] of the gt_violation stage) or "per_sample"
    (mu_draws fresh forward samples of each row's x0).  mu_floor: mu is floored here.  mu_lag: compare x~_{t-1}
    with ground truth at step t - mu_lag (1: the paper's and the authors' indexing).  vio_variance: "beta" or
    "posterior" for the one-step reverse sample.  guided, guide_scale, guide_rescale: the authors' variant.
    k_max: the term only on kept rows with 0-based step t <= k_max (None: every step, the paper), averaged over
    those rows (beyond the paper: where in k the term acts, issue 26 item 2).  x0: X0TermOptions of the
    x0-estimate term added beside this one (beyond the paper: both terms, issue 26 item 5), or None (the paper).
    """

    lam: float = 0.1
    mu_mode: str = "curve"
    mu_draws: int = 8
    mu_floor: float = 1e-3
    mu_lag: int = 1
    vio_variance: str = "beta"
    guided: bool = False
    guide_scale: float = 6.0
    guide_rescale: float = 0.7
    k_max: int | None = None
    x0: X0TermOptions | None = None

    def __post_init__(self):
        if isinstance(self.x0, dict):  # from a params dump
            object.__setattr__(self, "x0", X0TermOptions.of(**self.x0))
        if self.k_max is not None and self.k_max < 0:
            raise ValueError(f"violation term: k_max must be >= 0 or None, got {self.k_max}")
        if self.mu_mode not in MU_MODES:
            raise ValueError(f"unknown mu_mode {self.mu_mode!r}; expected one of {MU_MODES}")
        if self.vio_variance not in ("beta", "posterior"):
            raise ValueError(f"unknown vio_variance {self.vio_variance!r}; expected 'beta' or 'posterior'")

    @property
    def needs_curve(self) -> bool:
        """Whether the loss reads the ground-truth curve mu_GT (mu_mode "curve", or the x0 term's scale)."""
        return self.mu_mode == "curve" or (self.x0 is not None and self.x0.needs_curve)

    @classmethod
    def of(cls, **options) -> "ViolationTermOptions":
        """From keyword options, naming any unknown one (ValueError)."""
        allowed = [f.name for f in fields(cls)]
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ValueError(f"unknown violation-term options {unknown}; allowed: {allowed}")
        return cls(**options)


# The options class of each kind of constraint term (config's params classes name theirs in `kind`): the paper's
# term on x~_{k-1} and the x0-estimate term (x0_term).
TERM_OPTIONS = {"violation": ViolationTermOptions, "x0": X0TermOptions}


def _checked_curve(mu_curve, K, like):
    if mu_curve is None:
        raise ValueError("mu_mode='curve' needs mu_curve, a [K] tensor of ground-truth mean violations")
    mu_curve = torch.as_tensor(mu_curve, dtype=like.dtype, device=like.device)
    if mu_curve.shape != (K,):
        raise ValueError(f"mu_curve must have shape ({K},), got {tuple(mu_curve.shape)}")
    return mu_curve


def one_step_violation(model, schedule, x_t, t, y, out, z, violation_fn, opts, prediction, clip=None):
    """V of the one-step reverse sample x~_{t-1} of the rows given (paper Eq. reverse sample), clipped to the box.

    Paper: reuse the conditional prediction `out` of the L_diff pass, variance opts.vio_variance. guided=True is
    the authors' variant: two extra passes (conditional and null), (s + 1) out_c - s out_u CFG-rescaled, then the
    posterior variance and clipped x0 as in their p_sample.
    Args:
        clip: (lo, hi) [D] of the normalised box (Normaliser.unit_bounds), or None for [-1, 1].
    Returns:
        V [n], differentiable through the network.
    """
    if opts.guided:
        n, dev = len(t), x_t.device
        drop = torch.cat([torch.zeros(n, dtype=torch.bool, device=dev), torch.ones(n, dtype=torch.bool, device=dev)])
        both = model(torch.cat([x_t, x_t]), torch.cat([t, t]), torch.cat([y, y]), drop)
        out = cfg_combine(both[:n], both[n:], opts.guide_scale, opts.guide_rescale)
        variance, clip_x0 = "posterior", True
    else:
        variance, clip_x0 = opts.vio_variance, False
    eps = schedule.predict_eps(x_t, t, out, prediction)
    # x~_{t-1} = 1/sqrt(alpha_t) (x_t - beta_t / sqrt(1 - abar_t) eps) + sigma_t z, clipped to the data box
    x_prev = clip_box(schedule.reverse_step(x_t, t, eps, z, variance=variance, clip_x0=clip_x0, clip=clip), clip)
    return violation_fn(x_prev, y)


def mu_from_curve(mu_curve, t_mu):
    """mu_GT of each row: the ground-truth curve at its step t_mu [n]."""
    return mu_curve[t_mu]


@torch.no_grad()
def mu_per_sample(schedule, x0, t_mu, noise, y, violation_fn, clip=None):
    """mu_GT of each row: mean V over M forward samples q(x_{t_mu} | x0) of its own x0, clipped to the box.

    Args:
        x0: [n, D]; t_mu: [n]; noise: [n, M, D] standard normal draws; y: [n, d_y].
        clip: (lo, hi) [D] of the normalised box (Normaliser.unit_bounds), or None for [-1, 1].
    Returns:
        [n] (no gradient).
    """
    n, M, D = noise.shape
    x_gt = schedule.q_sample(x0.repeat_interleave(M, 0), t_mu.repeat_interleave(M), noise.reshape(n * M, D))
    return violation_fn(clip_box(x_gt, clip), y.repeat_interleave(M, 0)).view(n, M).mean(1)


@dataclass
class ForwardPass:
    """One batch's first draws and its L_diff pass: x0 [B, D], y [B, d_y], t [B], noise [B, D], drop [B] bool,
    x_t [B, D] the forward sample, out [B, D] the model's output, target [B, D] (eps or v)."""

    x0: torch.Tensor
    y: torch.Tensor
    t: torch.Tensor
    noise: torch.Tensor
    drop: torch.Tensor
    x_t: torch.Tensor
    out: torch.Tensor
    target: torch.Tensor


def diffusion_pass(model, schedule, x0, y, *, generator, prediction, p_uncond) -> ForwardPass:
    """Draw t ~ U{0..K-1} per row, eps and the drop mask ~ Bernoulli(p_uncond) (in this order), run the model.

    x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps (paper Eq. forward sample); out = model(x_t, t, y or null).
    """
    (B, D), dev = x0.shape, x0.device
    t = torch.randint(0, schedule.n_steps, (B,), generator=generator, device=generator.device).to(dev)
    noise = randn((B, D), generator, dev)
    drop = (torch.rand(B, generator=generator, device=generator.device) < p_uncond).to(dev)
    x_t = schedule.q_sample(x0, t, noise)
    out = model(x_t, t, y, drop)
    return ForwardPass(x0, y, t, noise, drop, x_t, out, schedule.target(x0, noise, t, prediction))


def violation_rows(model, schedule, fp: ForwardPass, keep, z, mu_noise, *, violation_fn, mu_curve, opts, **kw):
    """V / mu_GT of the kept rows: V of x~_{t-1} (one_step_violation), mu_GT at step max(t - mu_lag, 0).

    Args:
        fp: the batch's ForwardPass.  keep: [B] bool, the rows whose condition was kept.  z: [B, D] reverse-step
            noise.  mu_noise: [B, M, D] mu-draws (per_sample) or None.  kw: prediction and clip (as hybrid_loss).
    Returns:
        dict of [n] tensors over the n kept rows: t_kept, v (raw V, differentiable), mu (mu_GT, unfloored, no
        gradient), ratio = v / max(mu, mu_floor) (differentiable).
    """
    prediction, clip = kw["prediction"], kw["clip"]
    t = fp.t[keep]
    v = one_step_violation(
        model, schedule, fp.x_t[keep], t, fp.y[keep], fp.out[keep], z[keep], violation_fn, opts, prediction, clip
    )
    t_mu = (t - opts.mu_lag).clamp_min(0)
    if opts.mu_mode == "curve":
        mu = mu_from_curve(mu_curve, t_mu)
    else:
        mu = mu_per_sample(schedule, fp.x0[keep], t_mu, mu_noise[keep], fp.y[keep], violation_fn, clip)
    return dict(t_kept=t, v=v, mu=mu, ratio=v / mu.clamp_min(opts.mu_floor))


def _loss_rows(fp: ForwardPass, lam: float) -> dict:
    """The per-row tensors of the diagnostics (diffusion.diagnostics), kept rows still empty: t [B], sq_err [B]
    (the row's mean squared error: L_diff = mean(sq_err), differentiable), lam and the empty kept-row tensors."""
    empty = fp.out.new_zeros(0)
    rows = dict(t=fp.t, sq_err=(fp.out - fp.target).pow(2).mean(1), lam=lam)
    return {**rows, "t_kept": fp.t[:0], "v": empty, "mu": empty, "ratio": empty}


def _term_draws(x0, generator, opts):
    """The violation term's draws, after diffusion_pass's: z [B, D], then mu-draws [B, M, D] (per_sample) or None."""
    (B, D), dev = x0.shape, x0.device
    z = randn((B, D), generator, dev)
    return z, (randn((B, opts.mu_draws, D), generator, dev) if opts.mu_mode == "per_sample" else None)


def _violation_term_rows(model, schedule, fp: ForwardPass, generator, **term_fns) -> dict | None:
    """The paper term's kept rows (violation_rows), drawing z and mu's noise first (as long as a violation term is
    on, even when every condition is dropped and the term is zero); None when no condition was kept (or, with
    k_max, no kept row has t <= k_max). The draws do not depend on k_max.

    term_fns: violation_fn, mu_curve, opts, prediction, clip (violation_rows).
    """
    opts = term_fns["opts"]
    z, mu_noise = _term_draws(fp.x0, generator, opts)
    keep = ~fp.drop if opts.k_max is None else ~fp.drop & (fp.t <= opts.k_max)
    if not bool(keep.any()):
        return None
    return violation_rows(model, schedule, fp, keep, z, mu_noise, **term_fns)


def _record_term(result: dict, kept: dict, opts, *, rows: bool, dtype) -> None:
    """Add lam * mean(kept ratio) to hybrid_loss's `result` (in place), with its logged means (either term)."""
    ratio_mean = kept["ratio"].mean()
    result.update(
        loss=result["l_diff"] + opts.lam * ratio_mean,
        l_vio=kept["v"].mean(),
        ratio_mean=ratio_mean,
        floor_frac=(kept["mu"] < opts.mu_floor).to(dtype).mean(),
    )
    if rows:
        result["rows"].update(kept)


def _term_options(options, term) -> ViolationTermOptions | X0TermOptions:
    if options is not None and term:
        raise ValueError("give the violation-term options either as options= or as keywords, not both")
    return options if options is not None else ViolationTermOptions.of(**term)


def hybrid_loss(
    model,
    schedule,
    x0,
    y,
    *,
    generator,
    prediction="eps",
    p_uncond=0.1,
    violation_fn=None,
    mu_curve=None,
    options: ViolationTermOptions | None = None,
    clip=None,
    rows: bool = False,
    **term,
):
    """Diffusion loss with classifier-free condition dropout, plus the constraint-aligned violation term (or, with
    X0TermOptions, the x0-estimate term of x0_term, which draws nothing after diffusion_pass).

    Randomness (in this order: t ~ U{0..K-1} per row, eps, drop mask ~ Bernoulli(p_uncond), z, mu-draws) comes
    only from `generator`, with fixed shapes, so one generator seed gives one loss.

    L_diff = mean ||model(x_t, t, y or null) - target||^2, target = eps or v (paper Eq. diffusion model loss).
    L_vio (only if violation_fn): over the rows whose condition was kept, V of the one-step reverse sample
    x~_{t-1} (one_step_violation), divided by mu_GT at step max(t - mu_lag, 0) (mu_from_curve or mu_per_sample),
    floored at mu_floor. Hybrid loss (paper Eq. hybrid loss): L = L_diff + lam * mean(V / mu).

    Args:
        model: denoiser, model(x [B, D], t [B], y [B, d_y], drop_cond [B] bool) -> [B, D].
        schedule: DDPMSchedule on x0's device.
        x0: [B, D] clean normalised data.  y: [B, d_y] normalised condition.
        generator: torch.Generator (any device; draws are moved to x0's device).
        violation_fn: (x_norm [n, D], y [n, d_y]) -> V [n], differentiable; None gives the vanilla loss.
        mu_curve: [K] float tensor, mu[t] = E V(q_sample(x0, t)) (needed for mu_mode="curve").
        options: ViolationTermOptions built once (HybridLoss does), or X0TermOptions for the x0-estimate term
            (x0_term.x0_term_rows: lam * mean(w(k) V(clip(x^0)) / s) instead of the paper's term), or None for **term.
        clip: (lo, hi) [D] of the normalised box the violation term clips to (Normaliser.unit_bounds), None: [-1, 1].
        rows: also return "rows", the per-row tensors of the diagnostics (t, sq_err, lam, and over the kept rows
            t_kept, v, mu, ratio: violation_rows); the loss and its draws are the same either way.
        **term: its fields as keywords (lam, mu_mode, mu_draws, mu_floor, mu_lag, vio_variance, guided, ...).
    Returns:
        dict of scalar tensors: loss, l_diff, l_vio (mean raw V over kept rows), ratio_mean (mean V / mu),
        floor_frac (fraction of kept rows where the floor binds), zeros when vanilla; x0_ratio_mean, the x0 term's
        mean w V(x^0) / s when it is beside the paper's (its lam times it is in loss, not in rows), else zero.
    """
    check_prediction(prediction)
    opts = _term_options(options, term)
    if violation_fn is not None and opts.needs_curve:
        mu_curve = _checked_curve(mu_curve, schedule.n_steps, x0)
    fp = diffusion_pass(model, schedule, x0, y, generator=generator, prediction=prediction, p_uncond=p_uncond)
    l_diff = F.mse_loss(fp.out, fp.target)
    zero = l_diff.new_zeros(())
    result = dict(loss=l_diff, l_diff=l_diff, l_vio=zero, ratio_mean=zero, floor_frac=zero, x0_ratio_mean=zero)
    if rows:
        result["rows"] = _loss_rows(fp, opts.lam if violation_fn is not None else 0.0)
    if violation_fn is not None:
        term_fns = dict(violation_fn=violation_fn, mu_curve=mu_curve, opts=opts, prediction=prediction, clip=clip)
        _add_terms(result, model, schedule, fp, generator, rows=rows, **term_fns)
    return result


def _add_terms(result: dict, model, schedule, fp: ForwardPass, generator, *, rows: bool, **term_fns) -> None:
    """hybrid_loss's constraint terms added into `result`: the paper's term (or the x0 term alone), then the x0
    term beside the paper's when opts.x0 is set (it draws nothing, so the paper's draws come first either way)."""
    opts = term_fns["opts"]
    term_rows = x0_term_rows if isinstance(opts, X0TermOptions) else _violation_term_rows
    kept = term_rows(model, schedule, fp, generator, **term_fns)
    if kept is not None:  # no kept (selected) row: the term is zero, result unchanged
        _record_term(result, kept, opts, rows=rows, dtype=fp.x0.dtype)
    if isinstance(opts, ViolationTermOptions) and opts.x0 is not None:  # both terms: the x0 one draws nothing
        x0_kept = x0_term_rows(model, schedule, fp, generator, **{**term_fns, "opts": opts.x0})
        result["x0_ratio_mean"] = result["l_diff"].new_zeros(()) if x0_kept is None else x0_kept["ratio"].mean()
        result["loss"] = result["loss"] + opts.x0.lam * result["x0_ratio_mean"]


class HybridLoss:
    """hybrid_loss with its options fixed once: built from typed params, called on each batch.

    A violation term is on when `violation_fn` is given; its options are checked here, at construction, so a
    wrong option fails before the first training step.

    Args:
        schedule: DDPMSchedule.  prediction: "eps" or "v".  p_uncond: condition-dropout probability.
        violation_fn, mu_curve: as in hybrid_loss (None: the vanilla DDPM loss).
        clip: (lo, hi) [D] of the normalised box the violation term clips to (Normaliser.unit_bounds), None: [-1, 1].
        options: the term's options built once (ViolationTermOptions or X0TermOptions), or None: **term.
        **term: ViolationTermOptions of the violation term.
    """

    def __init__(
        self,
        schedule,
        *,
        prediction: str = "eps",
        p_uncond: float = 0.1,
        violation_fn=None,
        mu_curve=None,
        clip=None,
        options=None,
        **term,
    ):
        check_prediction(prediction)
        if (term or options is not None) and violation_fn is None:
            raise ValueError(f"violation-term options {sorted(term) or options} given without a violation_fn")
        opts = _term_options(options, term)
        if violation_fn is not None and opts.needs_curve and mu_curve is None:
            what = "mu_mode='curve'" if isinstance(opts, ViolationTermOptions) else f"scale={opts.scale!r}"
            raise ValueError(f"{what} needs mu_curve, a [K] tensor of ground-truth mean violations")
        self.schedule, self.violation_fn, self.mu_curve = schedule, violation_fn, mu_curve
        self.prediction, self.p_uncond, self.opts = prediction, p_uncond, opts
        self.clip = None if clip is None else tuple(torch.as_tensor(b, dtype=torch.float32) for b in clip)

    @classmethod
    def from_params(
        cls, schedule, *, prediction: str, p_uncond: float, term=None, violation_fn=None, mu_curve=None, clip=None
    ):
        """From config params: term = the arm's config.ViolationTermParams or X0TermParams (its class attribute
        `kind` picks the options class, TERM_OPTIONS), or None for the plain loss.

        clip: (lo, hi) [D] of the normalised box (Normaliser.unit_bounds), None for [-1, 1]; only the violation
        term clips, so the plain loss ignores it.
        """
        if term is None:
            return cls(schedule, prediction=prediction, p_uncond=p_uncond)
        return cls(
            schedule,
            prediction=prediction,
            p_uncond=p_uncond,
            violation_fn=violation_fn,
            mu_curve=mu_curve,
            clip=clip,
            options=TERM_OPTIONS[getattr(term, "kind", "violation")].of(**term.model_dump()),
        )

    @property
    def constrained(self) -> bool:
        return self.violation_fn is not None

    def to(self, device) -> "HybridLoss":
        """Move the mu_GT curve and the clip box (if any) to `device`; returns self."""
        if self.mu_curve is not None:
            self.mu_curve = torch.as_tensor(self.mu_curve, dtype=torch.float32).to(device)
        if self.clip is not None:
            self.clip = tuple(b.to(device) for b in self.clip)
        return self

    def __call__(self, model, x0, y, *, generator, rows: bool = False) -> dict:
        """hybrid_loss(model, schedule, x0, y, ...) with the fixed options: dict of scalar tensors (and with
        rows=True the per-row tensors of the diagnostics, "rows")."""
        return hybrid_loss(
            model,
            self.schedule,
            x0,
            y,
            generator=generator,
            violation_fn=self.violation_fn,
            mu_curve=self.mu_curve,
            prediction=self.prediction,
            p_uncond=self.p_uncond,
            options=self.opts,
            clip=self.clip,
            rows=rows,
        )
