"""Run infrastructure under every step: typed params and profiles, atomic I/O, logging, digests, machine, MLflow."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "Params": "config",  # params.yaml, typed and validated (sections: schema)
        "load_params": "config",
        "write_profile": "config",
        "InputError": "io",  # atomic writers and checked readers
        "DataError": "io",
        "read_parquet": "io",
        "write_json": "io",
        "write_parquet": "io",
        "setup_logging": "logs",
        "machine_tags": "machine",  # CPU, ISA level, library versions
        "run_stage": "runtime",  # a stage script's process set-up
        "set_up": "runtime",
        "stage_run": "tracking",  # the only MLflow user
    },
)
