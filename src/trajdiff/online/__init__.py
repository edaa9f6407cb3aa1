"""One instance at a time: a model and an instance in; candidates, warm-started solves, distinct optima out."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "solve_online": "instance",  # sample, refine, solve in a pool, dedupe
        "run_instance": "instance",
        "OnlineResult": "result",  # the optima found and when
        "project": "projection",  # terminal projection onto V = 0 (also the sample stage's *_proj arms)
        "project_table": "projection",
    },
)
