"""NLP solving: problems and guesses in, solve results out (a batch over worker processes, or a persistent pool)."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "SolverSpec": "parallel",  # what a worker needs to rebuild a problem's solver
        "solver_spec": "parallel",
        "solve_many": "parallel",  # a batch of solves over worker processes, results in task order
        "SolverPool": "pool",  # solver processes built once, for one instance at a time (online, Table 3)
    },
)
