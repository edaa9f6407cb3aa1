"""trajdiff: constraint-aligned diffusion models for trajectory optimisation, as a DVC + MLflow pipeline."""

import atexit
import gc

# Every stage (and each of its solver or training workers) is a short process that imports torch, pandas, CasADi and
# MLflow: about a million long-lived objects. Two costs of CPython's cyclic collector on them, none on the results:
# - at its default first-generation threshold (700 allocations) it runs ~1,000 times during those imports,
#   rescanning the growing heap: 1.5 s of CPU per process on a 2-CPU machine. At 50,000 it runs ~15 times (0.5 s);
#   cycles are still collected. A caller's own higher threshold is kept.
# - interpreter shutdown ends with a full collection over all of them, 2-3 s per process, only to free memory the
#   exit frees anyway: gc.freeze at exit takes them out of its reach (atexit handlers still run; Python never
#   promised __del__ of objects alive at exit).
if gc.get_threshold()[0] < 50_000:
    gc.set_threshold(50_000, *gc.get_threshold()[1:])
atexit.register(gc.freeze)


def lazy_api(package: str, api: dict[str, str]):
    """A package's module-level __getattr__ (PEP 562) that imports a public name's module on first use.

    A subpackage's __init__ names its public API this way without importing every module up front, so that a stage
    importing one module pays for that module's dependencies only (torch, CasADi, MLflow are imported where used).

    Args:
        package: the package's __name__.  api: public name -> the submodule (relative to the package) defining it.
    Returns:
        __getattr__(name) for the package's namespace.
    """
    import importlib

    def __getattr__(name: str):
        if name not in api:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{api[name]}"), name)

    return __getattr__
