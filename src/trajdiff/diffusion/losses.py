"""The paper's hybrid loss L = L_diff + lambda * mean_b[ V(x~_{k-1}, y) / mu_GT ] (vanilla DDPM loss when V is None)."""
import torch
import torch.nn.functional as F

from .schedule import _check_prediction

MU_MODES = ("curve", "per_sample")


def _randn(shape, generator, device):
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


def hybrid_loss(model, schedule, x0, y, *, generator, prediction="eps", p_uncond=0.1, violation_fn=None, lam=0.1,
                mu_curve=None, mu_mode="curve", mu_draws=8, mu_floor=1e-3, mu_lag=1, vio_variance="beta",
                guided=False, guide_scale=6.0, guide_rescale=0.7):
    """Diffusion loss with classifier-free condition dropout, plus the constraint-aligned violation term.

    Randomness (in this order: t ~ U{0..K-1} per row, eps, drop mask ~ Bernoulli(p_uncond), z, mu-draws) comes only
    from `generator`, with fixed shapes, so one generator seed gives one loss.

    L_diff = mean ||model(x_t, t, y or null) - target||^2, target = eps or v (paper Eq. diffusion model loss).
    L_vio (only if violation_fn): over the rows whose condition was kept, one reverse step (paper Eq. reverse sample)
    from x_t with the conditional prediction of the same forward pass (converted to eps), fresh z, clipped to
    [-1, 1]: x~_{t-1}; V = violation_fn(x~_{t-1}, y) with gradients through the network. mu_GT per row:
    mu_mode="curve": mu_curve[max(t - mu_lag, 0)];  mu_mode="per_sample": mean V over mu_draws fresh forward samples
    of x0 at step max(t - mu_lag, 0), clipped to [-1, 1] (no grad). mu_lag=1 (default) is the paper's and the authors'
    indexing (x~_{t-1} is compared with ground truth noised to step t-1); mu_lag=0 uses step t. mu is floored at
    mu_floor. Hybrid loss (paper Eq. hybrid loss): L = L_diff + lam * mean(V / mu).
    guided=True is the authors' variant: two extra passes (conditional and null) on the kept rows, guided
    (s + 1) out_c - s out_u with s=guide_scale, CFG-rescaled by guide_rescale, then the reverse step with the
    posterior variance and clipped x0 as in their p_sample.

    Args:
        model: denoiser, model(x [B, D], t [B], y [B, d_y], drop_cond [B] bool) -> [B, D].
        schedule: DDPMSchedule on x0's device.
        x0: [B, D] clean normalised data.  y: [B, d_y] normalised condition.
        generator: torch.Generator (any device; draws are moved to x0's device).
        violation_fn: (x_norm [n, D], y [n, d_y]) -> V [n], differentiable; None gives the vanilla loss.
        mu_curve: [K] float tensor, mu[t] = E V(q_sample(x0, t)) (needed for mu_mode="curve").
    Returns:
        dict of scalar tensors: loss, l_diff, l_vio (mean raw V over kept rows), ratio_mean (mean V / mu),
        floor_frac (fraction of kept rows where the floor binds); the last three are zeros when vanilla.
    """
    _check_prediction(prediction)
    if mu_mode not in MU_MODES:
        raise ValueError(f"unknown mu_mode {mu_mode!r}; expected one of {MU_MODES}")
    if vio_variance not in ("beta", "posterior"):
        raise ValueError(f"unknown vio_variance {vio_variance!r}; expected 'beta' or 'posterior'")
    K, (B, D), dev = schedule.n_steps, x0.shape, x0.device
    if violation_fn is not None and mu_mode == "curve":
        if mu_curve is None:
            raise ValueError("mu_mode='curve' needs mu_curve, a [K] tensor of ground-truth mean violations")
        mu_curve = torch.as_tensor(mu_curve, dtype=x0.dtype, device=dev)
        if mu_curve.shape != (K,):
            raise ValueError(f"mu_curve must have shape ({K},), got {tuple(mu_curve.shape)}")

    t = torch.randint(0, K, (B,), generator=generator, device=generator.device).to(dev)
    noise = _randn((B, D), generator, dev)
    drop = (torch.rand(B, generator=generator, device=generator.device) < p_uncond).to(dev)

    # L_diff: x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps (paper Eq. forward sample)
    x_t = schedule.q_sample(x0, t, noise)
    out = model(x_t, t, y, drop)
    l_diff = F.mse_loss(out, schedule.target(x0, noise, t, prediction))
    zero = l_diff.new_zeros(())
    if violation_fn is None:
        return dict(loss=l_diff, l_diff=l_diff, l_vio=zero, ratio_mean=zero, floor_frac=zero)

    z = _randn((B, D), generator, dev)
    mu_noise = _randn((B, mu_draws, D), generator, dev) if mu_mode == "per_sample" else None
    keep = ~drop
    if not bool(keep.any()):
        return dict(loss=l_diff, l_diff=l_diff, l_vio=zero, ratio_mean=zero, floor_frac=zero)
    xk, tk, yk = x_t[keep], t[keep], y[keep]
    if guided:  # authors' variant: guided eps = (s + 1) eps_c - s eps_u, rescaled, posterior variance
        n = len(tk)
        both = model(torch.cat([xk, xk]), torch.cat([tk, tk]), torch.cat([yk, yk]),
                     torch.cat([torch.zeros(n, dtype=torch.bool, device=dev), torch.ones(n, dtype=torch.bool, device=dev)]))
        out_k = cfg_combine(both[:n], both[n:], guide_scale, guide_rescale)
        variance, clip_x0 = "posterior", True
    else:  # paper: reuse the conditional prediction of the L_diff pass
        out_k, variance, clip_x0 = out[keep], vio_variance, False
    eps_k = schedule.predict_eps(xk, tk, out_k, prediction)
    # x~_{t-1} = 1/sqrt(alpha_t) (x_t - beta_t / sqrt(1 - abar_t) eps) + sigma_t z, clipped to the data box
    x_prev = schedule.reverse_step(xk, tk, eps_k, z[keep], variance=variance, clip_x0=clip_x0).clamp(-1.0, 1.0)
    v = violation_fn(x_prev, yk)

    t_mu = (tk - mu_lag).clamp_min(0)
    if mu_mode == "curve":
        mu = mu_curve[t_mu]
    else:  # per-sample mu_GT = E_eps V(x_{t-1}(x0, eps), y), one batch of n * mu_draws
        with torch.no_grad():
            n, M = len(tk), mu_draws
            x_gt = schedule.q_sample(x0[keep].repeat_interleave(M, 0), t_mu.repeat_interleave(M), mu_noise[keep].reshape(n * M, D))
            mu = violation_fn(x_gt.clamp(-1.0, 1.0), yk.repeat_interleave(M, 0)).view(n, M).mean(1)
    floored = mu < mu_floor
    ratio = v / mu.clamp_min(mu_floor)
    ratio_mean = ratio.mean()
    return dict(loss=l_diff + lam * ratio_mean, l_diff=l_diff, l_vio=v.mean(), ratio_mean=ratio_mean,
                floor_frac=floored.to(x0.dtype).mean())
