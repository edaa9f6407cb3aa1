"""Mixed precision: run the denoiser under torch.autocast (bf16 or fp16) and hand fp32 outputs back."""

import contextlib

import torch

PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def check_precision(precision: str, device) -> None:
    """Raise ValueError for an unknown precision or fp16 off CUDA (CPU autocast has no fp16 kernels worth having)."""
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
