"""The report's section on where one pipeline execution's time went: each stage kind's start-up and work."""

from __future__ import annotations


def timing_section(timing: dict, machine: dict) -> list[str]:
    """Markdown lines from tracking.pipeline_timing's record ([] when no stage run has its times).

    Args:
        timing: {"pipeline", "total_s", "startup_s", "work_s", "stages": {run: {"startup_s", "work_s"}}}.
        machine: machine.machine_tags() of the report's process (the pipeline's machine).
    """
    kinds: dict[str, list[float]] = {}
    for name, s in timing.get("stages", {}).items():
        kind = kinds.setdefault(name.split("-")[0], [0, 0.0, 0.0])
        kind[0], kind[1], kind[2] = kind[0] + 1, kind[1] + s["startup_s"], kind[2] + s["work_s"]
    if not kinds:
        return []
    where = f"{machine.get('machine.cpu')} ({machine.get('machine.isa')}, {machine.get('machine.cores')} cores)"
    return [
        "",
        "## Where the time went",
        "",
        f"Pipeline `{timing['pipeline']}` on {where}: {timing['total_s'] / 60:.1f} min from the first stage's start "
        "to the last one's end before this report; stage start-up (process start to its work: imports, params, the "
        f"MLflow run) {timing['startup_s'] / 60:.1f} min, work {timing['work_s'] / 60:.1f} min, the rest DVC's own.",
        "",
        "| stage | runs | start-up min | work min |",
        "|---|---|---|---|",
        *(f"| {k} | {n} | {up / 60:.1f} | {work / 60:.1f} |" for k, (n, up, work) in kinds.items()),
    ]
