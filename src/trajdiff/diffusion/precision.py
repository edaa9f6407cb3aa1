"""Mixed precision: the denoiser under torch.autocast (bf16 or fp16), fp32 outputs back; `auto` resolved per machine."""

import contextlib
import json
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from trajdiff.infra.machine import cpu_info, isa_level, machine_key

PRECISIONS = ("fp32", "bf16", "fp16")
REQUESTABLE = ("auto", *PRECISIONS)  # what params may say: auto is resolved by resolve_precision
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def check_precision(precision: str, device) -> None:
    """Raise ValueError for an unknown precision or fp16 off CUDA (CPU autocast has no fp16 kernels worth having)."""
    if precision == "auto":
        raise ValueError("precision 'auto' must be resolved first (diffusion.precision.resolve_precision)")
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
    if precision == "fp16" and torch.device(device).type != "cuda":
        raise ValueError(
            "precision 'fp16' needs a CUDA device (it trains with a gradient scaler); use 'bf16' on the CPU or 'fp32'"
        )


class AutocastModel:
    """Callable wrapper: model(x, t, y, drop) under autocast, output cast to fp32.

    Only the network runs in low precision; the schedule arithmetic, the reverse step and the violation V see
    fp32 tensors, and the parameters (and so the optimizer and the EMA) stay fp32. With precision="fp32" the
    wrapper is a plain pass-through. The wrapped module is `.module`.
    """

    def __init__(self, module: torch.nn.Module, precision: str = "fp32", device="cpu"):
        check_precision(precision, device)
        self.module, self.precision = module, precision
        self.device_type = torch.device(device).type

    def autocast(self):
        if self.precision == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device_type, dtype=_DTYPES[self.precision])

    def __call__(self, *args, **kwargs):
        with self.autocast():
            out = self.module(*args, **kwargs)
        return out.float()


def grad_scaler(precision: str, device) -> "torch.amp.GradScaler":
    """The loss scaler fp16 training needs; a disabled (pass-through) scaler for fp32 and bf16."""
    return torch.amp.GradScaler(torch.device(device).type, enabled=precision == "fp16")


# ---- precision: auto --------------------------------------------------------------------------------------------
# bf16 autocast is only fast where the hardware has bf16 arithmetic (CUDA; a CPU with AMX or AVX512-BF16). On an
# AVX2-only CPU torch emulates it: the train step ran 6.9-8.5x and DDPM sampling 5x slower than fp32 (AMD EPYC,
# docs/decisions.md#precision-auto). `auto` therefore picks bf16 only where it is native and, on a CPU, measured
# faster than fp32 on the caller's own step; the measurement is cached per machine and step (machine_key + key).

BF16_SPEEDUP_NEEDED = 0.9  # auto takes bf16 on a CPU only when its step takes < 0.9x fp32's


@dataclass(frozen=True)
class PrecisionChoice:
    """The precision a stage runs at, and why (logged as the MLflow tags precision / precision_reason)."""

    precision: str
    reason: str

    def tags(self, prefix: str = "") -> dict[str, str]:
        return {f"{prefix}precision": self.precision, f"{prefix}precision_reason": self.reason}


def time_precisions(step: Callable[[str], object], *, rounds: int = 3) -> dict[str, float]:
    """Median seconds of step(precision) for fp32 and bf16: one warm-up each, then `rounds` interleaved calls."""
    times = {"fp32": [], "bf16": []}
    for r in range(rounds + 1):
        for precision in times:
            t0 = time.perf_counter()
            step(precision)
            if r:  # round 0 warms up (allocations, oneDNN kernel selection)
                times[precision].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _cache_path() -> Path:
    return Path(os.environ.get("TRAJDIFF_CACHE_DIR") or Path.home() / ".cache" / "trajdiff") / "precision.json"


def resolve_precision(
    requested: str,
    device,
    *,
    step: Callable[[str], object] | None = None,
    key: str = "",
    native_bf16: bool | None = None,
    timer: Callable[..., dict[str, float]] = time_precisions,
) -> PrecisionChoice:
    """The concrete precision of `requested` (fp32, bf16, fp16 or auto) on `device`.

    An explicit precision is honoured (check_precision's errors apply). auto is bf16 on a CUDA device with bf16
    support; on a CPU, bf16 only when it has native bf16 (machine.cpu_info) and timer(step) measures bf16's step
    below BF16_SPEEDUP_NEEDED x fp32's; fp32 everywhere else.

    Args:
        requested: the params' value.  device: where the model runs.
        step: step(precision) runs the caller's own hot step once at that precision (a train step, a sampling
            pass); None on a native-bf16 CPU means fp32 (bf16 is never taken untimed on a CPU).
        key: what the step is (problem, model size, batch, threads); the timing is cached in
            $TRAJDIFF_CACHE_DIR/precision.json (default ~/.cache/trajdiff) under machine_key() + key.
        native_bf16: override of the CPU probe (tests).  timer: the timing function (tests pass a fake).
    Returns:
        PrecisionChoice(precision, reason).
    """
    if requested != "auto":
        check_precision(requested, device)
        return PrecisionChoice(requested, "set in params")
    if torch.device(device).type == "cuda":
        if torch.cuda.is_bf16_supported():
            return PrecisionChoice("bf16", "auto: CUDA with native bf16")
        return PrecisionChoice("fp32", "auto: this CUDA device has no bf16")
    native = cpu_info()["native_bf16"] if native_bf16 is None else native_bf16
    if not native:
        return PrecisionChoice("fp32", f"auto: no native bf16 on this CPU ({isa_level()}); emulated bf16 is slower")
    if step is None:
        return PrecisionChoice("fp32", "auto: native bf16, but no step to time")
    cache, entry = _cache_path(), f"{machine_key()}|{key}"
    try:
        times = json.loads(cache.read_text()).get(entry)
    except (OSError, ValueError):
        times = None
    if times is None:
        times = timer(step)
        _store(cache, entry, times)
    ratio = times["bf16"] / max(times["fp32"], 1e-12)
    choice = "bf16" if ratio < BF16_SPEEDUP_NEEDED else "fp32"
    return PrecisionChoice(choice, f"auto: native bf16 ({isa_level()}), its step measured at {ratio:.2f}x fp32's")


def _store(cache: Path, entry: str, times: dict[str, float]) -> None:
    """Add one timing to the cache file (best effort: an unwritable cache only costs a re-measurement)."""
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        data = json.loads(cache.read_text()) if cache.exists() else {}
        data[entry] = times
        tmp = cache.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        os.replace(tmp, cache)
    except (OSError, ValueError):
        pass
