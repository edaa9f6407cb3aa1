"""Scale-out: solves on a local Dask cluster give the same bytes as the local process pool."""

from __future__ import annotations

import hashlib

import pytest

from trajdiff.dataset.generate import generate
from trajdiff.problems import get_problem
from trajdiff.solving.parallel import SolverSpec


@pytest.mark.slow
def test_generate_on_a_dask_cluster_matches_the_process_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    problem = get_problem("tabletop")
    kw = dict(n_train=4, n_val=1, n_test=1, starts=3, test_starts=2, seed=11, dedupe_tol=1e-3, progress=False)
    generate(problem, SolverSpec("tabletop"), tmp_path / "pool", workers=2, **kw)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        generate(problem, SolverSpec("tabletop"), tmp_path / "dask", workers=2, cluster=cluster.scheduler_address, **kw)
    for name in ("problems.parquet", "solutions.parquet", "attempts.parquet"):
        a = hashlib.sha256((tmp_path / "pool" / name).read_bytes()).hexdigest()
        b = hashlib.sha256((tmp_path / "dask" / name).read_bytes()).hexdigest()
        assert a == b, name
