"""The probes' output: one JSON line per row on stdout, appended to --out too when given."""

import json


def emit(row: dict, out: str | None) -> None:
    """Print `row` as one JSON line and, with `out`, append the same line to that file."""
    line = json.dumps(row)
    print(line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")
