"""Classifier-free-guided sampling: K-step ancestral DDPM (the paper) or deterministic DDIM."""

import time

import torch

from .guidance import ViolationGuidance
from .losses import _randn, cfg_combine
from .precision import AutocastModel
from .schedule import _check_prediction, clip_box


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


@torch.no_grad()
def sample(
    model,
    schedule,
    y,
    *,
    generator,
    x_dim,
    prediction="eps",
    guidance=4.0,
    rescale=0.0,
    sampler="ddpm",
    ddim_steps=50,
    clip_x0=True,
    variance="beta",
    progress=False,
    precision="fp32",
    clip=None,
    guide: ViolationGuidance | None = None,
    branch=False,
    timings=None,
):
    """Draw one sample per condition row.

    ddpm: from x_{K-1} ~ N(0, I), for t = K-1 .. 0 apply the paper's reverse step with the guided noise
    eps_bar = (w + 1) eps(x, t, y) - w eps(x, t, null) (paper Eq. guided noise predictor), sigma_t^2 = beta_t
    (variance="beta", the paper) or the posterior variance ("posterior", the authors). With clip_x0 the mean is the
    posterior mean of the clean estimate clipped to the box (authors' code); without, the paper's formula verbatim.
    ddim: deterministic DDIM (eta = 0) over `ddim_steps` steps of the same K-step schedule; with clip_x0 the noise
    is re-derived from the clipped clean estimate.

    Args:
        model: denoiser, model(x, t, y, drop_cond) -> [B, D]; put in eval mode by the caller.
        schedule: DDPMSchedule on y's device.
        y: [B, d_y] normalised conditions; the device follows y.
        generator: torch.Generator for x_{K-1} and z (any device; draws are moved to y's device).
        x_dim: D.  prediction: "eps" or "v", what the model outputs.  guidance: w.  rescale: CFG-rescale phi.
        progress: False, True (tqdm) or a callable progress(i, total).
        precision: "fp32", "bf16" or "fp16" (CUDA): the network under autocast, the update in fp32.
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
    """
    _check_prediction(prediction)
    if sampler not in ("ddpm", "ddim"):
        raise ValueError(f"unknown sampler {sampler!r}; expected 'ddpm' or 'ddim'")
    if guide is not None and guide.active and sampler != "ddpm":
        raise ValueError(f"violation guidance needs the ddpm sampler, got sampler={sampler!r}")
    if branch and sampler != "ddpm":
        raise ValueError(f"branch needs the ddpm sampler, got sampler={sampler!r}")
    B, dev, K, branch_s, tail_s = y.shape[0], y.device, schedule.n_steps, 0.0, 0.0
    if sampler == "ddim" and not 1 <= ddim_steps <= K:
        raise ValueError(f"ddim_steps={ddim_steps} must be between 1 and the model's {K} diffusion steps")
    model = AutocastModel(model, precision, dev)
    x = _randn((B, x_dim), generator, dev)
    if sampler == "ddpm":

        def ddpm_step(x, step, noise, guided):
            t = torch.full((B,), step, dtype=torch.long, device=dev)
            eps = schedule.predict_eps(
                x, t, guided_output(model, x, t, y, guidance=guidance, rescale=rescale), prediction
            )
            shift = None
            if guided:  # guidance.ViolationGuidance: move the mean against grad V at the step's clean estimate
                x0 = schedule.predict_x0(x, t, eps, "eps")
                shift = guide.mean_shift(clip_box(x0, clip) if clip_x0 else x0, y, schedule.noise_std(t, x, variance))
            return schedule.reverse_step(
                x, t, eps, noise, variance=variance, clip_x0=clip_x0, clip=clip, mean_shift=shift
            )

        x_guided = None  # branch: the guided chain, split off the shared one at its first guided step
        for step in _progress(reversed(range(K)), progress, K):
            noise = _randn((B, x_dim), generator, dev) if step > 0 else None
            guided = guide is not None and guide.applies(step)
            if branch and guided:
                t0 = time.perf_counter()
                x_guided = ddpm_step(x if x_guided is None else x_guided, step, noise, True)
                t1 = time.perf_counter()
                x = ddpm_step(x, step, noise, False)
                branch_s, tail_s = branch_s + t1 - t0, tail_s + time.perf_counter() - t1
            else:
                x = ddpm_step(x, step, noise, guided and not branch)
        if branch:
            if timings is not None:
                timings["branch_s"] = timings.get("branch_s", 0.0) + branch_s
                timings["tail_s"] = timings.get("tail_s", 0.0) + tail_s
            return clip_box(x, clip), clip_box(x if x_guided is None else x_guided, clip)
        return clip_box(x, clip)

    times = torch.linspace(-1, K - 1, ddim_steps + 1).long().tolist()[::-1]  # [K-1, ..., -1]
    for step, step_next in _progress(list(zip(times[:-1], times[1:])), progress, ddim_steps):
        t = torch.full((B,), step, dtype=torch.long, device=dev)
        out = guided_output(model, x, t, y, guidance=guidance, rescale=rescale)
        x0 = schedule.predict_x0(x, t, out, prediction)
        if clip_x0:
            x0 = clip_box(x0, clip)
            eps = schedule.eps_from_x0(x, t, x0)
        else:
            eps = schedule.predict_eps(x, t, out, prediction)
        if step_next < 0:
            x = x0
        else:  # x_{t'} = sqrt(abar_{t'}) x0 + sqrt(1 - abar_{t'}) eps
            x = schedule.sqrt_alpha_bars[step_next] * x0 + schedule.sqrt_one_minus_alpha_bars[step_next] * eps
    return clip_box(x, clip)
