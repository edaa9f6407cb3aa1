"""trajdiff: constraint-aligned diffusion models for trajectory optimisation, as a DVC + MLflow pipeline."""

import gc

# Every stage is a short process that imports torch, pandas, CasADi and MLflow: about a million long-lived objects.
# At CPython's default first-generation threshold (700 allocations) the collector runs ~1,000 times during those
# imports, rescanning the growing heap: 1.5 s of CPU per stage process on a 2-CPU machine. At 50,000 it runs about
# 15 times (0.5 s); cycles are still collected. A caller's own higher threshold is kept.
if gc.get_threshold()[0] < 50_000:
    gc.set_threshold(50_000, *gc.get_threshold()[1:])
