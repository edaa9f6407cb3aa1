"""DDPM cosine noise schedule: forward sample, x0/eps/v conversions and the reverse step."""

import math

import torch

PREDICTIONS = ("eps", "v")


def cosine_beta_schedule(n_steps, s=0.008):
    """Nichol & Dhariwal cosine schedule, exactly as lucidrains' `cosine_beta_schedule` (float64).

    f(t) = cos(((t / K) + s) / (1 + s) * pi / 2)^2,  beta_t = 1 - f(t + 1) / f(t), clipped to <= 0.999.
    """
    x = torch.linspace(0, n_steps, n_steps + 1, dtype=torch.float64)
    f = torch.cos(((x / n_steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    f = f / f[0]
    return torch.clip(1 - f[1:] / f[:-1], 0, 0.999)


def clip_box(x, clip=None):
    """x clipped to the normalised box: clip = (lo, hi) tensors [D] broadcast over rows, or None for [-1, 1].

    Args:
        x: [..., D].  clip: (lo [D], hi [D]) tensors or arrays (taken in x's dtype and device), or None.
    Returns:
        [..., D] of x's dtype; with clip=None exactly x.clamp(-1.0, 1.0).
    """
    if clip is None:
        return x.clamp(-1.0, 1.0)
    lo, hi = (torch.as_tensor(b, dtype=x.dtype, device=x.device) for b in clip)
    return torch.clamp(x, lo, hi)


def check_prediction(prediction):
    """Raise ValueError unless `prediction` is one of PREDICTIONS."""
    if prediction not in PREDICTIONS:
        raise ValueError(f"unknown prediction {prediction!r}; expected one of {PREDICTIONS}")


class DDPMSchedule:
    """K-step DDPM schedule with 0-based step index t in {0, ..., K-1} (lucidrains convention).

    alpha_bars[t] = prod_{s<=t} (1 - beta_s); the reverse step at t produces x_{t-1}, and at t = 0 the
    clean estimate (no noise). All per-step tensors have shape [K], float32; per-row t is a LongTensor [B].

    Args:
        n_steps: K, the number of diffusion steps (paper: 500).
        s: cosine-schedule offset.
    """

    def __init__(self, *, n_steps=500, s=0.008):
        self.n_steps = n_steps
        betas = cosine_beta_schedule(n_steps, s)  # float64 for the derived quantities
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, 0)
        abar_prev = torch.cat([abar.new_ones(1), abar[:-1]])
        post_var = betas * (1.0 - abar_prev) / (1.0 - abar)
        tensors = dict(
            betas=betas,
            alphas=alphas,
            alpha_bars=abar,
            alpha_bars_prev=abar_prev,
            sqrt_alphas=alphas.sqrt(),
            sqrt_alpha_bars=abar.sqrt(),
            sqrt_one_minus_alpha_bars=(1 - abar).sqrt(),
            sqrt_recip_alpha_bars=(1 / abar).sqrt(),
            sqrt_recipm1_alpha_bars=(1 / abar - 1).sqrt(),
            posterior_variance=post_var,
            posterior_mean_coef1=betas * abar_prev.sqrt() / (1 - abar),
            posterior_mean_coef2=(1 - abar_prev) * alphas.sqrt() / (1 - abar),
        )
        for name, val in tensors.items():
            setattr(self, name, val.to(torch.float32))
        self._names = tuple(tensors)

    def to(self, device):
        """Move every schedule tensor to `device` (in place); returns self."""
        for name in self._names:
            setattr(self, name, getattr(self, name).to(device))
        return self

    @property
    def device(self):
        return self.betas.device

    def _at(self, a, t, x):
        """Gather a[t] per row and shape it to broadcast against x ([B] -> [B, 1, ...])."""
        return a[t].view(-1, *([1] * (x.dim() - 1)))

    def q_sample(self, x0, t, noise):
        """Forward sample, paper Eq. (forward sample): x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps.

        Args:
            x0: [B, D] clean data.  t: [B] long.  noise: [B, D] standard normal eps.
        Returns:
            [B, D] noised x_t.
        """
        return self._at(self.sqrt_alpha_bars, t, x0) * x0 + self._at(self.sqrt_one_minus_alpha_bars, t, x0) * noise

    def target(self, x0, noise, t, prediction="eps"):
        """Regression target of the denoiser: eps, or v = sqrt(abar) eps - sqrt(1 - abar) x0 (Salimans & Ho).

        Returns:
            [B, D] target.
        """
        check_prediction(prediction)
        if prediction == "eps":
            return noise
        return self._at(self.sqrt_alpha_bars, t, x0) * noise - self._at(self.sqrt_one_minus_alpha_bars, t, x0) * x0

    def predict_x0(self, x_t, t, model_out, prediction="eps"):
        """Clean-data estimate from the model output.

        eps: x0 = (x_t - sqrt(1 - abar) eps) / sqrt(abar);  v: x0 = sqrt(abar) x_t - sqrt(1 - abar) v.

        Returns:
            [B, D] x0_hat (not clipped).
        """
        check_prediction(prediction)
        if prediction == "eps":
            return (
                self._at(self.sqrt_recip_alpha_bars, t, x_t) * x_t
                - self._at(self.sqrt_recipm1_alpha_bars, t, x_t) * model_out
            )
        return (
            self._at(self.sqrt_alpha_bars, t, x_t) * x_t - self._at(self.sqrt_one_minus_alpha_bars, t, x_t) * model_out
        )

    def predict_eps(self, x_t, t, model_out, prediction="eps"):
        """Noise estimate from the model output. v: eps = sqrt(1 - abar) x_t + sqrt(abar) v.

        Returns:
            [B, D] eps_hat.
        """
        check_prediction(prediction)
        if prediction == "eps":
            return model_out
        return (
            self._at(self.sqrt_one_minus_alpha_bars, t, x_t) * x_t + self._at(self.sqrt_alpha_bars, t, x_t) * model_out
        )

    def eps_from_x0(self, x_t, t, x0):
        """Noise implied by a (possibly clipped) clean estimate: eps = (x_t / sqrt(abar) - x0) / sqrt(1/abar - 1)."""
        return (self._at(self.sqrt_recip_alpha_bars, t, x_t) * x_t - x0) / self._at(
            self.sqrt_recipm1_alpha_bars, t, x_t
        )

    def posterior_mean(self, x0_hat, x_t, t):
        """Mean of q(x_{t-1} | x_t, x0): coef1_t x0_hat + coef2_t x_t (at t = 0 this is x0_hat).

        Returns:
            [B, D] posterior mean.
        """
        return self._at(self.posterior_mean_coef1, t, x_t) * x0_hat + self._at(self.posterior_mean_coef2, t, x_t) * x_t

    def noise_std(self, t, x, variance="beta"):
        """sigma_t of the reverse step per row, shaped to broadcast against x: sqrt(beta_t) ("beta", the paper) or
        the posterior std sqrt(beta_t (1 - abar_{t-1}) / (1 - abar_t)) ("posterior", the authors' code)."""
        if variance == "beta":
            var = self.betas
        elif variance == "posterior":
            var = self.posterior_variance
        else:
            raise ValueError(f"unknown variance {variance!r}; expected 'beta' or 'posterior'")
        return self._at(var.sqrt(), t, x)

    def reverse_step(self, x_t, t, eps_hat, noise, *, variance="beta", clip_x0=False, clip=None, mean_shift=None):
        """One ancestral step x_t -> x_{t-1}, paper Eq. (reverse sample):

            x_{t-1} = 1/sqrt(alpha_t) (x_t - beta_t / sqrt(1 - abar_t) eps_hat) + sigma_t z,

        with sigma_t^2 = beta_t (variance="beta", the paper) or the posterior variance
        beta_t (1 - abar_{t-1}) / (1 - abar_t) (variance="posterior", the authors' code). With clip_x0=True
        the mean is instead the posterior mean of the clean estimate clipped to the box `clip` (authors' code).
        Rows with t == 0 get no noise, so they return the clean estimate.

        Args:
            x_t: [B, D].  t: [B] long.  eps_hat: [B, D] (guided or conditional) noise prediction.
            noise: [B, D] standard normal z, or None for the mean only.
            clip: (lo, hi) tensors [D] of the normalised box (Normaliser.unit_bounds), or None for [-1, 1].
            mean_shift: [B, D] subtracted from the mean before the noise is added (guidance.ViolationGuidance),
                or None.
        Returns:
            [B, D] x_{t-1}.
        """
        if clip_x0:
            x0_hat = clip_box(self.predict_x0(x_t, t, eps_hat, "eps"), clip)
            mean = self.posterior_mean(x0_hat, x_t, t)
        else:
            coef = self._at(self.betas, t, x_t) / self._at(self.sqrt_one_minus_alpha_bars, t, x_t)
            mean = (x_t - coef * eps_hat) / self._at(self.sqrt_alphas, t, x_t)
        if mean_shift is not None:
            mean = mean - mean_shift
        if noise is None:
            return mean
        nonzero = (t > 0).to(x_t.dtype).view(-1, *([1] * (x_t.dim() - 1)))  # no noise where t == 0
        return mean + nonzero * self.noise_std(t, x_t, variance) * noise
