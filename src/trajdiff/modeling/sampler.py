"""Drawing candidate solutions for unseen problems: the trained CFG DDPM, the uniform and the retrieval baselines."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import torch

from trajdiff.diffusion.guidance import ViolationGuidance
from trajdiff.diffusion.precision import AutocastModel, PrecisionChoice, resolve_precision
from trajdiff.diffusion.sampling import sample
from trajdiff.infra.config import SamplingParams
from trajdiff.problems import Normaliser, Problem


def model_samples(
    problem: Problem,
    model,
    schedule,
    norm: Normaliser,
    p: np.ndarray,
    *,
    n_samples: int,
    prediction: str,
    cfg: SamplingParams,
    generator: torch.Generator,
    device="cpu",
    progress: bool = True,
    guide: dict | None = None,
) -> tuple[np.ndarray, float]:
    """n_samples per problem from the model, batched across problems.

    Args:
        p: [n_problems, P] physical parameters of the unseen problems.
        cfg: the sampling params; cfg.guidance[problem.name] is the CFG weight w.
        guide: violation guidance of the last reverse steps, {"last_steps", "scale", "max_move"}
            (diffusion.guidance.ViolationGuidance, on this problem's V), or None.
    Returns:
        x [n_problems * n_samples, D] physical (problem-major order) and the sampling
        wall time per sample (batch time / batch size, summed over batches).
    """
    args = (problem, _Net(model, schedule, norm, prediction), p, n_samples, cfg, generator, device, progress)
    (x,), wall, _ = _batches(*args, guide=guide, branch=False)
    return x, wall / max(len(x), 1)


def model_sample_pair(
    problem: Problem,
    model,
    schedule,
    norm: Normaliser,
    p: np.ndarray,
    *,
    n_samples: int,
    prediction: str,
    cfg: SamplingParams,
    generator: torch.Generator,
    guide: dict,
    device="cpu",
    progress: bool = True,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The unguided and the violation-guided samples of the same noise, from one pass (sample(branch=True)).

    Both are bit for bit what model_samples returns with guide=None and with `guide`, for the same generator.

    Returns:
        x, x_guided (each [n_problems * n_samples, D] physical), the unguided chain's wall time per sample, and
        guidance's extra time per sample: the guided chain's last guide["last_steps"] steps (network passes and V
        gradients) less the unguided chain's same steps, both timed in this pass.
    """
    args = (problem, _Net(model, schedule, norm, prediction), p, n_samples, cfg, generator, device, progress)
    (x, x_guided), wall, (branch_s, tail_s) = _batches(*args, guide=guide, branch=True)
    n = max(len(x), 1)
    return x, x_guided, (wall - branch_s) / n, (branch_s - tail_s) / n


class _Net(NamedTuple):
    """A trained denoiser with what sampling it needs: its schedule, normaliser and prediction target."""

    model: torch.nn.Module
    schedule: object
    norm: Normaliser
    prediction: str


def _batches(problem, net: _Net, p, n_samples, cfg, generator, device, progress, *, guide, branch):
    """model_samples and model_sample_pair: (the outputs, physical [M, D] each), total wall s, and the s of the
    guided chain's steps and of the unguided chain's over the same steps."""
    model, schedule, norm, prediction = net
    y = torch.as_tensor(norm.y_to_unit(problem.condition_features(p)), dtype=torch.float32)
    y = y.repeat_interleave(n_samples, 0).to(device)
    clip = norm.unit_bounds(y)  # the physical box in normalised space ([-1, 1] for the box normaliser)
    vg = ViolationGuidance(problem.model_violation(norm), **guide) if guide else None
    if cfg.precision == "auto":  # callers that did not resolve it (probes): the stage's choice, from its cache
        choice = sampling_precision(cfg, problem, model, rows=len(y), device=device)
        cfg = cfg.model_copy(update={"precision": choice.precision})
    outs, wall, timings = [], 0.0, {}
    for i in range(0, len(y), cfg.batch_size):
        yb = y[i : i + cfg.batch_size]
        t0 = time.perf_counter()
        xb = sample(
            model,
            schedule,
            yb,
            generator=generator,
            x_dim=problem.x_dim,
            prediction=prediction,
            guidance=cfg.guidance[problem.name],
            rescale=cfg.rescale,
            sampler=cfg.sampler,
            ddim_steps=cfg.ddim_steps,
            precision=cfg.precision,
            progress=progress,
            clip=clip,
            guide=vg,
            branch=branch,
            timings=timings,
        )
        xb = xb if branch else (xb,)
        if xb[0].is_cuda:
            torch.cuda.synchronize()
        wall += time.perf_counter() - t0
        outs.append([part.cpu() for part in xb])
    parts = [torch.cat(col).double() if outs else torch.zeros(0, problem.x_dim) for col in zip(*outs)]
    return (
        [norm.x_from_unit(z).numpy() for z in parts],
        wall,
        (timings.get("branch_s", 0.0), timings.get("tail_s", 0.0)),
    )


SPLIT_STREAM = {"test": 0, "val": 1}  # val draws its noise from another stream than test


def noise_stream(sampling_seed: int, model_seed: int, split: str) -> torch.Generator:
    """The generator of one (model seed, split)'s sampling noise: seed sampling_seed * 1_000_003 + model_seed +
    7_919 * SPLIT_STREAM[split], so val and test draw apart and every seed has its own stream (the sample stage's;
    a val probe that calls it draws exactly the pipeline's val samples)."""
    if split not in SPLIT_STREAM:
        raise ValueError(f"split must be one of {sorted(SPLIT_STREAM)}, got {split!r}")
    return torch.Generator().manual_seed(sampling_seed * 1_000_003 + model_seed + 7_919 * SPLIT_STREAM[split])


def uniform_samples(
    problem: Problem, norm: Normaliser, n_problems: int, n_samples: int, generator: torch.Generator
) -> np.ndarray:
    """The paper's uniform baseline: x uniform in the physical box, drawn in normalised space and mapped back.

    z = z_lo + u (z_hi - z_lo), u ~ U[0, 1) per component, with (z_lo, z_hi) = norm.unit_bounds(); for the box
    normaliser z_hi - z_lo == 2 and z_lo == -1 exactly, so z == u * 2 - 1 bit for bit.

    Returns:
        x [n_problems * n_samples, D] physical.
    """
    u = torch.rand(n_problems * n_samples, problem.x_dim, generator=generator, dtype=torch.float64)
    z_lo, z_hi = norm.unit_bounds(u)
    return norm.x_from_unit(z_lo + u * (z_hi - z_lo)).numpy()


@dataclass(frozen=True)
class RetrievalIndex:
    """The training instances the retrieval arm searches: one row per train instance with a solution.

    Attributes:
        ids: their problem_ids, ascending [N] (the order that breaks distance ties).
        y: their condition features in the models' normalised space (Normaliser.y_to_unit) [N, d_y], float64.
        x: each one's best-objective training solution (lowest t_f = x[0]), physical [N, D].
    """

    ids: np.ndarray
    y: np.ndarray
    x: np.ndarray


def retrieval_index(
    problem: Problem, norm: Normaliser, x: np.ndarray, p: np.ndarray, ids: np.ndarray
) -> RetrievalIndex:
    """The retrieval arm's index of the train split's solutions (generate.load_split(..., "train")).

    The solutions file holds only converged, feasible solves, so each instance's best is its lowest objective t_f
    (x[:, 0]); equal objectives keep the first solution in the file's order.

    Args:
        x: train solutions, physical [M, D]; p: their instances' physical parameters [M, P]; ids: their problem_id
            [M] (several rows per instance: its kept random starts).
    Returns:
        the index, instances by ascending problem_id.
    """
    ids = np.asarray(ids)
    order = np.lexsort((np.arange(len(ids)), x[:, 0], ids))  # by id, then objective, then file order
    first = order[np.r_[True, ids[order][1:] != ids[order][:-1]]] if len(order) else order
    y = np.asarray(norm.y_to_unit(problem.condition_features(p[first])), dtype=np.float64)
    return RetrievalIndex(ids=ids[first], y=y, x=np.asarray(x[first], dtype=np.float64))


def check_retrieval(problem: Problem, index: RetrievalIndex, n_samples: int) -> None:
    """Raise ValueError when n_samples candidates per problem need more distinct training instances than the index
    has (each candidate comes from another neighbour)."""
    if n_samples > len(index.ids):
        raise ValueError(
            f"nearest-neighbour retrieval: {n_samples} candidates per problem need {n_samples} distinct training "
            f"instances with a solution, the train split has {len(index.ids)} (lower sample_sizes.{problem.name} "
            "or generate more training instances)"
        )


def nearest_samples(
    problem: Problem, norm: Normaliser, index: RetrievalIndex, p: np.ndarray, n_samples: int, *, chunk: int = 1024
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The retrieval baseline: candidate j of a problem is the best training solution of its j-th nearest training
    instance (Euclidean distance of the normalised condition features; ties by problem_id), so the n_samples
    candidates of a problem come from n_samples distinct training instances.

    The queries are searched in chunks of `chunk` problems (torch.cdist without the matrix-product shortcut, so
    equal distances stay equal and the problem_id tie-break holds).

    Args:
        index: retrieval_index of the train split; p: [n_problems, P] physical parameters of the unseen problems.
    Returns:
        x [n_problems * n_samples, D] physical (problem-major, sample_idx j = j-th nearest), the neighbours'
        problem_ids and distances (each [n_problems * n_samples]), and the wall time per candidate of the
        search (normalising the queries, the distances, the sort and the gather; the index is built beforehand,
        as a model is loaded beforehand).
    Raises:
        ValueError: n_samples above the number of training instances with a solution.
    """
    check_retrieval(problem, index, n_samples)
    t0 = time.perf_counter()
    y_train = torch.as_tensor(index.y)
    q = torch.as_tensor(np.asarray(norm.y_to_unit(problem.condition_features(p)), dtype=np.float64))
    nn, dist = [], []
    for i in range(0, len(q), chunk):
        d = torch.cdist(q[i : i + chunk], y_train, compute_mode="donot_use_mm_for_euclid_dist")
        d_sorted, j = torch.sort(d, dim=1, stable=True)  # ids ascend along the index: ties keep the lower id
        nn.append(j[:, :n_samples])
        dist.append(d_sorted[:, :n_samples])
    rows = torch.cat(nn).reshape(-1).numpy() if nn else np.zeros(0, np.int64)
    x = index.x[rows]
    wall = time.perf_counter() - t0
    d = torch.cat(dist).reshape(-1).numpy() if dist else np.zeros(0)
    return x, index.ids[rows], d, wall / max(len(x), 1)


def samples_table(
    problem: Problem, x: np.ndarray, p: np.ndarray, ids: np.ndarray, *, n_samples: int, method: str, model_seed: int
) -> pa.Table:
    """samples.parquet: problem_id, method, model_seed, sample_idx, x, violation and its terms."""
    pr = np.repeat(p, n_samples, 0)
    with torch.no_grad():
        terms = problem.violation_terms(torch.as_tensor(x), torch.as_tensor(pr))
    cols = {
        "problem_id": np.repeat(ids, n_samples).astype(np.int64),
        "method": [method] * len(x),
        "model_seed": np.full(len(x), model_seed, np.int64),
        "sample_idx": np.tile(np.arange(n_samples), len(ids)).astype(np.int64),
        "x": [row.tolist() for row in x],
        "violation": sum(terms.values()).numpy(),
    }
    cols.update({f"v_{k}": v.numpy() for k, v in terms.items()})
    return pa.table(cols)


def sampling_precision(cfg: SamplingParams, problem: Problem, model, *, rows: int, device="cpu") -> PrecisionChoice:
    """sampling.precision resolved on this machine (diffusion.precision.resolve_precision): for auto on a CPU with
    native bf16, the timed step is 10 reverse-step network passes of `model` at the sampling batch (with CFG's
    doubled rows when the problem's w > 0) on the stage's threads."""
    batch = max(1, min(cfg.batch_size, rows)) * (2 if cfg.guidance[problem.name] > 0 else 1)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(batch, problem.x_dim, generator=gen).to(device)
    y = torch.randn(batch, problem.cond_dim, generator=gen).to(device)
    t, drop = torch.full((batch,), 10, dtype=torch.long, device=device), torch.zeros(batch, dtype=torch.bool)

    @torch.no_grad()
    def step(precision: str) -> None:
        net = AutocastModel(model, precision, device)
        for _ in range(10):
            net(x, t, y, drop.to(device))

    key = f"sample|{problem.name}|{sum(w.numel() for w in model.parameters())}|b{batch}|t{torch.get_num_threads()}"
    return resolve_precision(cfg.precision, device, step=step, key=key)
