"""The tables step: samples and solves in; the paper's Tables 1-2, warm starts, Table 3 and their intervals out."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "table1": "paper_tables",  # raw-sample violation (Table 1)
        "table2": "paper_tables",  # warm-start time (Table 2)
        "warm_start": "warmstart",  # the solver warm-started from sampled candidates
        "run_table": "time_to_solution",  # Table 3: one instance at a time
        "paired_bootstrap": "bootstrap",  # two-level intervals over model seeds and problems
        "violation_cdf_figure": "figures",
    },
)
