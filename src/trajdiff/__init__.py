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
