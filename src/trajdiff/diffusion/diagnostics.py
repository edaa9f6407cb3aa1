"""Where in k the violation term acts: per diffusion-step bucket V / mu_GT, mu_GT and the two loss parts' gradients."""

from __future__ import annotations

import math

import torch

# Bucket edges on the loss's 0-based diffusion step t (x~_{t-1} is compared with mu_GT near step t): the buckets are
# t < 10, 10 <= t < 50, 50 <= t < 200 and t >= 200.
BUCKET_EDGES = (10, 50, 200)
# Window sums per bucket, over the kept rows of every step since the last diagnostic row: rows, V / mu_GT, mu_GT,
# V, rows where mu_floor binds.
STATS = ("n", "ratio", "mu", "v", "floor")
GRADS = ("g_vio", "g_diff", "g_ratio")  # ||grad lam * mean(V/mu)||, ||grad L_diff||, their ratio


def bucket_labels(edges=BUCKET_EDGES) -> tuple[str, ...]:
    """Column-safe names of the buckets: k0_10, k10_50, k50_200, k200_up for the default edges."""
    lows = (0, *edges)
    return tuple(f"k{lo}_{hi}" for lo, hi in zip(lows, edges)) + (f"k{lows[-1]}_up",)


def bucket_of(t: torch.Tensor, edges=BUCKET_EDGES) -> torch.Tensor:
    """Bucket index of each step: i with edges[i - 1] <= t < edges[i] (0 below edges[0], len(edges) from the last).

    Args:
        t: [n] long 0-based diffusion steps.
    Returns:
        [n] long in {0, ..., len(edges)}.
    """
    return torch.bucketize(t, torch.as_tensor(edges, dtype=t.dtype, device=t.device), right=True)


def diag_columns(edges=BUCKET_EDGES) -> tuple[str, ...]:
    """The columns of a diagnostic row: step, the totals of GRADS, then STATS (as means) and GRADS per bucket."""
    per_bucket = tuple(f"{s}_{b}" for b in bucket_labels(edges) for s in STATS + GRADS)
    return ("step", *GRADS, *per_bucket)


@torch.no_grad()
def bucket_sums(rows: dict, mu_floor: float, edges=BUCKET_EDGES) -> torch.Tensor:
    """Sums of STATS per bucket over one batch's kept rows (detached: nothing here reaches the gradient).

    Args:
        rows: hybrid_loss's "rows": t_kept, ratio, mu, v [n] over the kept rows.
    Returns:
        [len(edges) + 1, len(STATS)] float32 sums (the first column counts rows).
    """
    t = rows["t_kept"]
    cols = [torch.ones_like(rows["ratio"]), rows["ratio"], rows["mu"], rows["v"], (rows["mu"] < mu_floor)]
    values = torch.stack([c.detach().float() for c in cols], 1)
    out = values.new_zeros(len(edges) + 1, len(STATS))
    return out.index_add_(0, bucket_of(t, edges), values)


def _flat_grad(part: torch.Tensor | None, params: list) -> torch.Tensor:
    """d part / d params as one flat vector, the graph retained (zeros for part None: a bucket with no rows)."""
    if part is None:
        return torch.cat([p.detach().new_zeros(p.numel()) for p in params])
    grads = torch.autograd.grad(part, params, retain_graph=True, allow_unused=True)
    return torch.cat([(g if g is not None else p.new_zeros(p.shape)).reshape(-1) for g, p in zip(grads, params)])


def gradient_norms(rows: dict, params, edges=BUCKET_EDGES) -> dict[str, float]:
    """||d/dtheta|| of the violation term lam * mean_kept(V / mu) and of L_diff = mean_B(sq_err), per bucket.

    A bucket's part is its rows' share of the loss part: lam * sum_{kept, t in bucket} ratio / n_kept for the term,
    sum_{t in bucket} sq_err / B for L_diff, so the parts of the buckets add up to the loss parts (paper Eq. hybrid
    loss), whose gradient norms are the totals. One torch.autograd.grad per non-empty part, graph retained: nothing
    is accumulated in .grad, the training step's backward that follows is unchanged.
    Args:
        rows: hybrid_loss's "rows" (t, sq_err [B]; lam; t_kept, ratio [n], differentiable).
        params: the model's parameters (those without requires_grad are skipped).
    Returns:
        {"g_vio", "g_diff", "g_ratio" (= g_vio / g_diff)} and the same with _<bucket label> per bucket.
    """
    params = [p for p in params if p.requires_grad]
    B, n = len(rows["t"]), len(rows["t_kept"])
    which = {"g_diff": bucket_of(rows["t"], edges), "g_vio": bucket_of(rows["t_kept"], edges)}
    per_row = {"g_diff": rows["sq_err"] / B, "g_vio": rows["ratio"] * (rows["lam"] / max(n, 1))}
    out, total = {}, {}
    for i, label in enumerate(bucket_labels(edges)):
        for key in ("g_vio", "g_diff"):
            mask = which[key] == i
            g = _flat_grad(per_row[key][mask].sum() if bool(mask.any()) else None, params)
            total[key] = g if key not in total else total[key] + g
            out[f"{key}_{label}"] = g.norm().item()
        out[f"g_ratio_{label}"] = _ratio(out[f"g_vio_{label}"], out[f"g_diff_{label}"])
    out.update(g_vio=total["g_vio"].norm().item(), g_diff=total["g_diff"].norm().item())
    out["g_ratio"] = _ratio(out["g_vio"], out["g_diff"])
    return out


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


def diag_row(step: int, sums: list[float], grads: dict[str, float], edges=BUCKET_EDGES) -> dict[str, float]:
    """One diagnostic row: the window's STATS sums (flattened bucket_sums, added over steps) as means per bucket
    (n as the row count; NaN where a bucket saw no rows) and the gradient norms of gradient_norms."""
    row = {"step": step, **{k: grads[k] for k in GRADS}}
    width = len(STATS)
    for i, label in enumerate(bucket_labels(edges)):
        n, *rest = sums[i * width : (i + 1) * width]
        row[f"n_{label}"] = n
        row.update({f"{s}_{label}": (v / n if n else math.nan) for s, v in zip(STATS[1:], rest)})
        row.update({f"{g}_{label}": grads[f"{g}_{label}"] for g in GRADS})
    return row


def draw_diagnostics(fig, rows: list[dict], edges=BUCKET_EDGES, title: str = "") -> None:
    """Three panels on a matplotlib figure, one line per bucket: V / mu_GT, mu_GT and g_vio / g_diff against step."""
    steps = [r["step"] for r in rows]
    panels = (("ratio", "V(x~) / mu_GT"), ("mu", "mu_GT"), ("g_ratio", "|grad lam V/mu| / |grad L_diff|"))
    axes = fig.subplots(1, len(panels))
    for ax, (stat, name) in zip(axes, panels):
        for label in bucket_labels(edges):
            ax.plot(steps, [r[f"{stat}_{label}"] for r in rows], label=label, lw=1)
        if stat == "g_ratio":
            ax.plot(steps, [r["g_ratio"] for r in rows], label="all", color="k", lw=1.5)
        if stat == "ratio":
            ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
        ax.set_yscale("log"), ax.set_xlabel("step"), ax.set_title(name, fontsize=9)
    axes[-1].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10, y=1.03)
