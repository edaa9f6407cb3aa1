"""What machine a stage runs on: CPU model, ISA level, native bf16, library versions (MLflow tags, summary.json)."""

from __future__ import annotations

import functools
import os
import platform
import re
import sys


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else platform.processor()."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _flag(name: str) -> bool:
    """torch.cpu's ISA probe `_is_<name>_supported` (False where this torch has none)."""
    import torch

    probe = getattr(torch.cpu, f"_is_{name}_supported", None)
    return bool(probe()) if probe is not None else False


@functools.cache
def cpu_info() -> dict[str, object]:
    """The CPU as the speed choices see it.

    Returns:
        {"cpu": model name, "isa": torch's CPU capability (e.g. "AVX2", "AVX512"), "amx": AMX tiles,
        "avx512_bf16": the AVX512-BF16 instructions, "native_bf16": amx or avx512_bf16, "cores": os.cpu_count()}.
    """
    import torch

    amx, avx512_bf16 = _flag("amx_tile"), _flag("avx512_bf16")
    return {
        "cpu": _cpu_model(),
        "isa": torch.backends.cpu.get_cpu_capability(),
        "amx": amx,
        "avx512_bf16": avx512_bf16,
        "native_bf16": amx or avx512_bf16,
        "cores": os.cpu_count() or 1,
    }


def isa_level() -> str:
    """One word for the CPU's vector level: AMX, AVX512-BF16, or torch's capability (AVX512, AVX2, ...)."""
    info = cpu_info()
    if info["amx"]:
        return "AMX"
    return "AVX512-BF16" if info["avx512_bf16"] else str(info["isa"])


def _onednn_version() -> str:
    import torch

    match = re.search(r"MKL-DNN v([\d.]+)", torch.__config__.show())
    return match.group(1) if match else "none"


def _mkl_version() -> str:
    import torch

    match = re.search(r"Math Kernel Library Version ([\w.\-]+)", torch.__config__.show())
    return match.group(1) if match else "none"


def machine_tags() -> dict[str, str]:
    """The machine as string tags: machine.cpu, machine.isa, machine.cores, machine.cuda, torch, mkl, onednn.

    The ISA level and torch's build (CUDA device, MKL, oneDNN) are torch's probes, read only where torch is loaded
    already: a process that has not loaded it (the evaluate stage; generate and warmstart when their run opens)
    records the CPU, its cores and the installed torch version, and "not loaded" for the rest, rather than pay the
    import for its tags.
    """
    return dict(_machine_tags("torch" in sys.modules))


@functools.cache
def _machine_tags(torch_loaded: bool) -> tuple[tuple[str, str], ...]:
    tags = {"machine.cpu": _cpu_model(), "machine.cores": str(os.cpu_count() or 1)}
    if torch_loaded:
        import torch

        cuda = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
        tags |= {"machine.isa": isa_level(), "machine.cuda": cuda, "machine.torch": torch.__version__}
        tags |= {"machine.mkl": _mkl_version(), "machine.onednn": _onednn_version()}
    else:  # the ISA level is torch's probe too
        from importlib.metadata import version

        tags |= {"machine.isa": "not loaded", "machine.cuda": "not loaded", "machine.torch": version("torch")}
        tags |= {"machine.mkl": "not loaded", "machine.onednn": "not loaded"}
    return tuple(tags.items())


def machine_key() -> str:
    """What a cached speed measurement is valid for: CPU model, ISA level, core count and torch version."""
    t = machine_tags()
    return f"{t['machine.cpu']}|{t['machine.isa']}|{t['machine.cores']}|{t['machine.cuda']}|{t['machine.torch']}"
