"""Conditional denoisers (1-D conv U-Net and residual MLP) with FiLM conditioning and CFG null token, plus EMA."""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

NULL_TOKENS = ("learned", "zeros")


def count_parameters(model):
    """Number of trainable parameters of `model`."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of the integer diffusion step: [B] -> [B, dim]."""

    def __init__(self, dim, theta=10000):
        super().__init__()
        self.dim, self.theta = dim, theta

    def forward(self, t):
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * -(math.log(self.theta) / (half - 1)))
        arg = t.float()[:, None] * freqs[None]
        return torch.cat([arg.sin(), arg.cos()], -1)


def time_mlp(freq_dim, time_dim):
    """Sinusoidal step embedding followed by an MLP (lucidrains): [B] -> [B, time_dim]."""
    return nn.Sequential(
        SinusoidalPosEmb(freq_dim), nn.Linear(freq_dim, time_dim), nn.GELU(), nn.Linear(time_dim, time_dim)
    )


class CondEmbed(nn.Module):
    """Condition MLP d_y -> 256 -> 512 (GELU between, none after, as the authors) with the CFG null condition.

    null_token="learned": a dropped row's embedding is replaced by a learned vector (ours, default);
    null_token="zeros": a dropped row's y is replaced by zeros before the MLP (the authors' choice).
    """

    def __init__(self, cond_dim, hidden=(256, 512), null_token="learned"):
        super().__init__()
        if null_token not in NULL_TOKENS:
            raise ValueError(f"unknown null_token {null_token!r}; expected one of {NULL_TOKENS}")
        dims = (cond_dim, *hidden)
        layers = []
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(d_in, d_out), nn.GELU()]
        self.mlp = nn.Sequential(*layers[:-1])
        self.null_token, self.out_dim = null_token, dims[-1]
        self.null = nn.Parameter(torch.randn(dims[-1])) if null_token == "learned" else None

    def forward(self, y, drop_cond=None):
        """y: [B, d_y]; drop_cond: [B] bool or None (keep all). Returns [B, hidden[-1]]."""
        if drop_cond is None:
            return self.mlp(y)
        drop = drop_cond.view(-1, 1)
        if self.null_token == "zeros":
            return self.mlp(torch.where(drop, torch.zeros_like(y), y))
        return torch.where(drop, self.null.to(y.dtype).expand(len(y), -1), self.mlp(y))


# ---------------------------------------------------------------------------------------------- 1-D U-Net


class Block(nn.Module):
    """conv(k=3) -> GroupNorm -> FiLM x (1 + scale) + shift -> SiLU."""

    def __init__(self, dim, dim_out, groups=8):
        super().__init__()
        self.proj = nn.Conv1d(dim, dim_out, 3, padding=1)
        self.norm = nn.GroupNorm(math.gcd(groups, dim_out), dim_out)

    def forward(self, x, scale_shift=None):
        x = self.norm(self.proj(x))
        if scale_shift is not None:
            scale, shift = scale_shift
            x = x * (scale + 1) + shift
        return F.silu(x)


class ResBlock(nn.Module):
    """Residual block of two Blocks; FiLM (scale, shift) from the (step + condition) embedding in the first."""

    def __init__(self, dim, dim_out, *, emb_dim, groups=8):
        super().__init__()
        self.film = nn.Sequential(nn.SiLU(), nn.Linear(emb_dim, dim_out * 2))
        self.block1 = Block(dim, dim_out, groups)
        self.block2 = Block(dim_out, dim_out, groups)
        self.res_conv = nn.Conv1d(dim, dim_out, 1) if dim != dim_out else nn.Identity()

    def forward(self, x, emb):
        scale_shift = self.film(emb)[:, :, None].chunk(2, dim=1)
        return self.block2(self.block1(x, scale_shift)) + self.res_conv(x)


class UNet1D(nn.Module):
    """The paper's 1-D convolutional U-Net over the control sequence (lucidrains/authors' Unet1D layout, no attention).

    x [B, 1 + N*C] is viewed as a sequence [B, C + 1, N]: the C control channels plus t_f broadcast as an extra
    channel; the length is zero-padded on the right to a multiple of 2^(len(mults) - 1) and cropped after.
    The output's controls come from the first C channels, t_f from the mean over length of the last channel.

    Parameter counts (N = 80, C = 2, cond_dim 14): base_width 128, mults (4, 4, 8) -> 71,634,051 (the authors' code,
    which adds linear attention, has about 74 M); base_width 32, mults (1, 2, 4) -> 2,179,427.

    Args:
        n_steps: N, trajectory steps.  channels: C, controls per step.  cond_dim: d_y.
        base_width: width of the first conv; level widths are base_width * mults (paper: 512/512/1024).
        cond_hidden: condition-MLP widths.  time_dim: step-embedding width (default 4 * base_width).
        null_token: "learned" or "zeros" CFG null condition.  groups: GroupNorm groups.
    """

    def __init__(
        self,
        *,
        n_steps,
        channels,
        cond_dim,
        base_width=128,
        mults=(4, 4, 8),
        cond_hidden=(256, 512),
        time_dim=None,
        null_token="learned",
        groups=8,
    ):
        super().__init__()
        self.n_steps, self.channels = n_steps, channels
        mult = 2 ** (len(mults) - 1)
        self.pad = (-n_steps) % mult
        time_dim = time_dim or 4 * base_width
        self.time_mlp = time_mlp(base_width, time_dim)
        self.cond = CondEmbed(cond_dim, cond_hidden, null_token)
        emb_dim = time_dim + self.cond.out_dim
        res = lambda a, b: ResBlock(a, b, emb_dim=emb_dim, groups=groups)

        self.init_conv = nn.Conv1d(channels + 1, base_width, 7, padding=3)
        dims = [base_width, *(base_width * m for m in mults)]
        in_out = list(zip(dims[:-1], dims[1:]))
        self.downs, self.ups = nn.ModuleList(), nn.ModuleList()
        for i, (d_in, d_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            down = nn.Conv1d(d_in, d_out, 3, padding=1) if last else nn.Conv1d(d_in, d_out, 4, 2, 1)
            self.downs.append(nn.ModuleList([res(d_in, d_in), res(d_in, d_in), down]))
        self.mid1, self.mid2 = res(dims[-1], dims[-1]), res(dims[-1], dims[-1])
        for i, (d_in, d_out) in enumerate(reversed(in_out)):
            last = i == len(in_out) - 1
            up = (
                nn.Conv1d(d_out, d_in, 3, padding=1)
                if last
                else nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(d_out, d_in, 3, padding=1))
            )
            self.ups.append(nn.ModuleList([res(d_out + d_in, d_out), res(d_out + d_in, d_out), up]))
        self.final_res = res(2 * base_width, base_width)
        self.final_conv = nn.Conv1d(base_width, channels + 1, 1)

    def forward(self, x, t, y, drop_cond=None):
        """Denoiser output (eps or v) for x.

        Args:
            x: [B, D] noisy data, D = 1 + N*C.  t: [B] long step.  y: [B, d_y].  drop_cond: [B] bool (True = null).
        Returns:
            [B, D].
        """
        B, N, C = x.shape[0], self.n_steps, self.channels
        seq = torch.cat([x[:, 1:].reshape(B, N, C).transpose(1, 2), x[:, :1, None].expand(B, 1, N)], 1)  # [B, C+1, N]
        h = self.init_conv(F.pad(seq, (0, self.pad)))
        emb = torch.cat([self.time_mlp(t), self.cond(y, drop_cond)], -1)
        r, skips = h, []
        for b1, b2, down in self.downs:
            h = b1(h, emb)
            skips.append(h)
            h = b2(h, emb)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, emb), emb)
        for b1, b2, up in self.ups:
            h = b1(torch.cat([h, skips.pop()], 1), emb)
            h = b2(torch.cat([h, skips.pop()], 1), emb)
            h = up(h)
        out = self.final_conv(self.final_res(torch.cat([h, r], 1), emb))[:, :, :N]
        return torch.cat([out[:, C].mean(-1, keepdim=True), out[:, :C].transpose(1, 2).reshape(B, N * C)], 1)


# ---------------------------------------------------------------------------------------------- residual MLP


class MLPBlock(nn.Module):
    """Pre-norm residual MLP block: LayerNorm -> FiLM -> SiLU -> Linear -> SiLU -> Linear, added to the input."""

    def __init__(self, width, emb_dim):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Sequential(nn.SiLU(), nn.Linear(emb_dim, 2 * width))
        self.fc1, self.fc2 = nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x, emb):
        scale, shift = self.film(emb).chunk(2, -1)
        h = F.silu(self.norm(x) * (1 + scale) + shift)
        return x + self.fc2(F.silu(self.fc1(h)))


class ResMLP(nn.Module):
    """Residual-MLP denoiser on the flat x (the spec's laptop prototype), FiLM-conditioned like UNet1D.

    The step and condition embeddings are concatenated and projected to `width`; each block takes its FiLM
    (scale, shift) from that. Parameter count with dim 161, cond_dim 14, width 384, 4 blocks: 3,171,233.

    Args:
        dim: D.  cond_dim: d_y.  width: hidden width.  n_blocks: residual blocks.
        cond_hidden: condition-MLP widths.  time_dim: step-embedding width (default width).
        null_token: "learned" or "zeros" CFG null condition.
    """

    def __init__(
        self, *, dim, cond_dim, width=384, n_blocks=4, cond_hidden=(256, 512), time_dim=None, null_token="learned"
    ):
        super().__init__()
        time_dim = time_dim or width
        self.time_mlp = time_mlp(min(128, time_dim), time_dim)
        self.cond = CondEmbed(cond_dim, cond_hidden, null_token)
        self.emb_proj = nn.Sequential(nn.Linear(time_dim + self.cond.out_dim, width), nn.SiLU())
        self.inp = nn.Linear(dim, width)
        self.blocks = nn.ModuleList(MLPBlock(width, width) for _ in range(n_blocks))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.SiLU(), nn.Linear(width, dim))

    def forward(self, x, t, y, drop_cond=None):
        """x: [B, D], t: [B] long, y: [B, d_y], drop_cond: [B] bool. Returns [B, D]."""
        emb = self.emb_proj(torch.cat([self.time_mlp(t), self.cond(y, drop_cond)], -1))
        h = self.inp(x)
        for block in self.blocks:
            h = block(h, emb)
        return self.out(h)


def build_denoiser(*, kind="unet", x_dim, n_steps, channels, cond_dim, **kwargs):
    """Factory: kind="unet" -> UNet1D, kind="mlp" -> ResMLP; extra keyword arguments go to the constructor."""
    if x_dim != 1 + n_steps * channels:
        raise ValueError(f"x_dim {x_dim} != 1 + n_steps * channels = {1 + n_steps * channels}")
    if kind == "unet":
        return UNet1D(n_steps=n_steps, channels=channels, cond_dim=cond_dim, **kwargs)
    if kind == "mlp":
        return ResMLP(dim=x_dim, cond_dim=cond_dim, **kwargs)
    raise ValueError(f"unknown denoiser kind {kind!r}; expected 'unet' or 'mlp'")


class EMA:
    """Exponential moving average of a model's weights: shadow <- decay * shadow + (1 - decay) * weights."""

    def __init__(self, model, *, decay=0.995):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model):
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].lerp_(v, 1.0 - self.decay)
            else:
                self.shadow[k].copy_(v)

    @torch.no_grad()
    def copy_to(self, model):
        """Load the averaged weights into `model` (same architecture)."""
        model.load_state_dict(self.shadow)

    def state_dict(self):
        return {"decay": self.decay, "shadow": {k: v.clone() for k, v in self.shadow.items()}}

    def load_state_dict(self, state):
        self.decay = state["decay"]
        for k, v in state["shadow"].items():
            self.shadow[k].copy_(v)
