"""Classifier-free-guided sampling: K-step ancestral DDPM (the paper), deterministic DDIM or DPM-Solver++(2M)."""

import math
import time
from dataclasses import dataclass

import torch

from trajdiff.diffusion.guidance import ViolationGuidance
from trajdiff.diffusion.losses import cfg_combine, randn
from trajdiff.diffusion.precision import AutocastModel
from trajdiff.diffusion.schedule import check_prediction, clip_box
from trajdiff.infra.config import SAMPLERS, keyword_group, no_other_keywords


def guided_output(model, x, t, y, *, guidance, rescale=0.0):
    """Guided model output (w + 1) out(x, t, y) - w out(x, t, null), conditional and null in ONE forward of 2B rows.

    Guidance is applied to the raw model output (eps or v; the combination is the same in either space since eps
    is affine in v); the CFG-rescale is applied in that space too (as in the authors' code). guidance == 0 does
    only the conditional pass.

    Args:
        x: [B, D].  t: [B] long.  y: [B, d_y].  guidance: w.  rescale: phi.
    Returns:
        [B, D].
    """
    B = x.shape[0]
    if guidance == 0:
        return model(x, t, y, torch.zeros(B, dtype=torch.bool, device=x.device))
    drop = torch.cat(
        [torch.zeros(B, dtype=torch.bool, device=x.device), torch.ones(B, dtype=torch.bool, device=x.device)]
    )
    out = model(torch.cat([x, x]), torch.cat([t, t]), torch.cat([y, y]), drop)
    return cfg_combine(out[:B], out[B:], guidance, rescale)


def _progress(iterable, progress, total):
    if progress is True:
        from tqdm.auto import tqdm

        return tqdm(iterable, total=total, desc="sampling", leave=False)
    if callable(progress):
        return ((progress(i, total), item)[1] for i, item in enumerate(iterable))
    return iterable


@dataclass(frozen=True)
class SampleOptions:
    """How the reverse process runs: sample()'s keywords that say which chain is drawn (see sample for each).

    Attributes:
        prediction: "eps" or "v", what the model outputs.  guidance: the CFG weight w.  rescale: CFG-rescale phi.
        sampler: "ddpm", "ddim" or "dpmpp2m".  ddim_steps: the steps of the deterministic samplers (ddim, dpmpp2m).
        clip_x0: clip the clean estimate to the box.  variance: "beta" or "posterior", sigma_t^2 of a ddpm step.
        precision: "fp32", "bf16" or "fp16".
    """

    prediction: str = "eps"
    guidance: float = 4.0
    rescale: float = 0.0
    sampler: str = "ddpm"
    ddim_steps: int = 50
    clip_x0: bool = True
    variance: str = "beta"
    precision: str = "fp32"


@torch.no_grad()
def sample(
    model,
    schedule,
    y,
    *,
    generator,
    x_dim,
    options: SampleOptions | None = None,
    progress=False,
    clip=None,
    guide: ViolationGuidance | None = None,
    branch=False,
    timings=None,
    **keywords,
):
    """Draw one sample per condition row.

    ddpm: from x_{K-1} ~ N(0, I), for t = K-1 .. 0 apply the paper's reverse step with the guided noise
    eps_bar = (w + 1) eps(x, t, y) - w eps(x, t, null) (paper Eq. guided noise predictor), sigma_t^2 = beta_t
    (variance="beta", the paper) or the posterior variance ("posterior", the authors). With clip_x0 the mean is the
    posterior mean of the clean estimate clipped to the box (authors' code); without, the paper's formula verbatim.
    ddim: deterministic DDIM (eta = 0) over `ddim_steps` steps of the same K-step schedule; with clip_x0 the noise
    is re-derived from the clipped clean estimate. dpmpp2m: DPM-Solver++(2M) at the same times (_Chain.dpmpp2m).

    Args:
        model: denoiser, model(x, t, y, drop_cond) -> [B, D]; put in eval mode by the caller.
        schedule: DDPMSchedule on y's device.
        y: [B, d_y] normalised conditions; the device follows y.
        generator: torch.Generator for x_{K-1} and z (any device; draws are moved to y's device).
        x_dim: D.
        options: SampleOptions, or its fields as keywords (prediction="eps" or "v", what the model outputs;
            guidance: w; rescale: CFG-rescale phi; sampler, ddim_steps, clip_x0, variance; precision: "fp32",
            "bf16" or "fp16" (CUDA): the network under autocast, the update in fp32); keywords override options.
        progress: False, True (tqdm) or a callable progress(i, total).
        clip: (lo, hi) [D] of the normalised box (Normaliser.unit_bounds), or None for [-1, 1].
        guide: violation guidance of the last reverse steps (ddpm only), or None; an inactive guide (0 steps or
            scale 0) leaves the samples bit for bit as without it.
        branch: with a guide, return the unguided and the guided samples of the same noise from one pass: the
            chains are shared until the first guided step and then run side by side on the same z, each in its own
            forward of B rows, so both are bit for bit what two separate calls (guide=None, guide) return, at the
            cost of one pass plus guide.last_steps guided steps.
        timings: a dict; with branch, its "branch_s" and "tail_s" grow by the wall time of the guided chain's steps
            and of the unguided chain's steps over the same last steps.
    Returns:
        [B, D] samples clipped to the box; with branch, the pair (unguided, guided).
    Raises:
        ValueError: an unknown sampler or prediction, ddim_steps outside 1..K, or guidance or branch with ddim.
        TypeError: a keyword that is not one of these.
    """
    opts = keyword_group(SampleOptions, options, keywords)
    no_other_keywords(keywords, "sample")
    _check_options(opts, schedule.n_steps, guide, branch)
    chain = _Chain(AutocastModel(model, opts.precision, y.device), schedule, y, opts, clip, guide)
    x = randn((y.shape[0], x_dim), generator, y.device)
    if opts.sampler == "ddim":
        return chain.ddim(x, progress)
    if opts.sampler == "dpmpp2m":
        return chain.dpmpp2m(x, progress)
    x, x_guided = chain.ddpm(x, generator, progress, branch, timings)
    return (clip_box(x, clip), clip_box(x_guided, clip)) if branch else clip_box(x, clip)


def _check_options(opts: SampleOptions, K: int, guide, branch) -> None:
    check_prediction(opts.prediction)
    if opts.sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {opts.sampler!r}; expected one of {SAMPLERS}")
    if guide is not None and guide.active and opts.sampler != "ddpm":
        raise ValueError(f"violation guidance needs the ddpm sampler, got sampler={opts.sampler!r}")
    if branch and opts.sampler != "ddpm":
        raise ValueError(f"branch needs the ddpm sampler, got sampler={opts.sampler!r}")
    if opts.sampler != "ddpm" and not 1 <= opts.ddim_steps <= K:
        raise ValueError(f"ddim_steps={opts.ddim_steps} must be between 1 and the model's {K} diffusion steps")


@dataclass(frozen=True)
class _Chain:
    """One sample() call's reverse process: the (autocast) model, the schedule, the conditions and the options."""

    model: AutocastModel
    schedule: object
    y: torch.Tensor
    opts: SampleOptions
    clip: tuple | None
    guide: ViolationGuidance | None

    def _t(self, step: int) -> torch.Tensor:
        return torch.full((self.y.shape[0],), step, dtype=torch.long, device=self.y.device)

    def _output(self, x, t):
        return guided_output(self.model, x, t, self.y, guidance=self.opts.guidance, rescale=self.opts.rescale)

    def ddpm_step(self, x, step, noise, guided):
        """One reverse step t = step from x with the step's noise z (None at t = 0); guided: move the mean."""
        opts, schedule, t = self.opts, self.schedule, self._t(step)
        eps = schedule.predict_eps(x, t, self._output(x, t), opts.prediction)
        shift = None
        if guided:  # guidance.ViolationGuidance: move the mean against grad V at the step's clean estimate
            x0 = schedule.predict_x0(x, t, eps, "eps")
            x0 = clip_box(x0, self.clip) if opts.clip_x0 else x0
            shift = self.guide.mean_shift(x0, self.y, schedule.noise_std(t, x, opts.variance))
        return schedule.reverse_step(
            x, t, eps, noise, variance=opts.variance, clip_x0=opts.clip_x0, clip=self.clip, mean_shift=shift
        )

    def ddpm(self, x, generator, progress, branch, timings):
        """The K ddpm steps from x_{K-1} = x: (x_0, the guided chain's x_0 with branch, else None), not clipped.

        Each step draws its z (t > 0) from `generator` before the step; with branch the guided chain splits off
        the shared one at its first guided step and both take the same z from then on.
        """
        B, dev, K = self.y.shape[0], self.y.device, self.schedule.n_steps
        x_guided, branch_s, tail_s = None, 0.0, 0.0
        for step in _progress(reversed(range(K)), progress, K):
            noise = randn((B, x.shape[1]), generator, dev) if step > 0 else None
            guided = self.guide is not None and self.guide.applies(step)
            if branch and guided:
                t0 = time.perf_counter()
                x_guided = self.ddpm_step(x if x_guided is None else x_guided, step, noise, True)
                t1 = time.perf_counter()
                x = self.ddpm_step(x, step, noise, False)
                branch_s, tail_s = branch_s + t1 - t0, tail_s + time.perf_counter() - t1
            else:
                x = self.ddpm_step(x, step, noise, guided and not branch)
        if not branch:
            return x, None
        if timings is not None:
            timings["branch_s"] = timings.get("branch_s", 0.0) + branch_s
            timings["tail_s"] = timings.get("tail_s", 0.0) + tail_s
        return x, x if x_guided is None else x_guided

    def ddim(self, x, progress):
        """Deterministic DDIM (eta = 0) from x_{K-1} = x over opts.ddim_steps steps: x_0 clipped to the box."""
        opts, schedule = self.opts, self.schedule
        times = torch.linspace(-1, schedule.n_steps - 1, opts.ddim_steps + 1).long().tolist()[::-1]  # [K-1, .., -1]
        for step, step_next in _progress(list(zip(times[:-1], times[1:])), progress, opts.ddim_steps):
            t = self._t(step)
            out = self._output(x, t)
            x0 = schedule.predict_x0(x, t, out, opts.prediction)
            if opts.clip_x0:
                x0 = clip_box(x0, self.clip)
                eps = schedule.eps_from_x0(x, t, x0)
            else:
                eps = schedule.predict_eps(x, t, out, opts.prediction)
            if step_next < 0:
                x = x0
            else:  # x_{t'} = sqrt(abar_{t'}) x0 + sqrt(1 - abar_{t'}) eps
                x = schedule.sqrt_alpha_bars[step_next] * x0 + schedule.sqrt_one_minus_alpha_bars[step_next] * eps
        return clip_box(x, self.clip)

    def _times(self) -> list[int]:
        """The deterministic samplers' times [K-1, .., -1] (opts.ddim_steps steps; -1: the clean sample)."""
        return torch.linspace(-1, self.schedule.n_steps - 1, self.opts.ddim_steps + 1).long().tolist()[::-1]

    def _clean(self, x, step):
        """The clean estimate x0(x_t, t) from the guided output, clipped to the box with clip_x0."""
        t = self._t(step)
        x0 = self.schedule.predict_x0(x, t, self._output(x, t), self.opts.prediction)
        return clip_box(x0, self.clip) if self.opts.clip_x0 else x0

    def dpmpp2m(self, x, progress):
        """DPM-Solver++(2M) from x_{K-1} = x over opts.ddim_steps steps: x_0 clipped to the box.

        The second-order multistep solver of the probability-flow ODE in data prediction (Lu et al. 2022,
        arXiv:2211.01095); the last step is first order (to sigma = 0: x_0 = the clean estimate), as diffusers'
        DPMSolverMultistepScheduler with final_sigmas_type="zero". With clip_x0 each clean estimate is clipped to
        the box before it enters the update.

        With alpha_t = sqrt(abar_t), sigma_t = sqrt(1 - abar_t), lambda_t = log(alpha_t / sigma_t) and h_i =
        lambda_{t_i} - lambda_{t_{i-1}} (paper Eq. 9 and Alg. 2):
            x_{t_i} = (sigma_{t_i} / sigma_{t_{i-1}}) x_{t_{i-1}} - alpha_{t_i} (exp(-h_i) - 1) D_i,
        D_1 = x0_{t_0} (first order), D_i = (1 + 1 / (2 r_i)) x0_{t_{i-1}} - 1 / (2 r_i) x0_{t_{i-2}} with r_i =
        h_{i-1} / h_i; the step to t = -1 (sigma = 0) returns the last clean estimate.
        """
        sab, s1ab = self.schedule.sqrt_alpha_bars.double(), self.schedule.sqrt_one_minus_alpha_bars.double()
        lam = lambda t: math.log(sab[t] / s1ab[t])  # noqa: E731 - log-SNR / 2 at one time
        prev_x0, prev_h = None, None
        times = self._times()
        for step, step_next in _progress(list(zip(times[:-1], times[1:])), progress, self.opts.ddim_steps):
            x0 = self._clean(x, step)
            if step_next < 0:
                return clip_box(x0, self.clip)
            h = lam(step_next) - lam(step)
            d = x0
            if prev_x0 is not None:  # second order from the previous clean estimate (Alg. 2, line 6)
                r = prev_h / h
                d = (1 + 1 / (2 * r)) * x0 - (1 / (2 * r)) * prev_x0
            x = float(s1ab[step_next] / s1ab[step]) * x - float(sab[step_next] * math.expm1(-h)) * d
            prev_x0, prev_h = x0, h
        return clip_box(x, self.clip)
