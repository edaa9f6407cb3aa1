"""The house rule of the package: which step may import which, read off the code's imports, and its diagram.

`python -m trajdiff.infra.layers` rewrites the diagram in docs/architecture.md; tests/test_layers.py fails on an
import against the rule or on a circle between modules.
"""

from __future__ import annotations

import argparse
import ast
import logging
from collections import Counter
from pathlib import Path

from trajdiff.infra.logs import setup_logging

logger = logging.getLogger(__name__)
PACKAGE_DIR = Path(__file__).resolve().parents[1]  # src/trajdiff
# Floors, bottom first. A module may import its own package and any package on a lower floor, nothing else: the data
# flows problems -> data -> models -> samples -> tables -> report, and no step reaches back up. Packages on one floor
# (problems, diffusion) do not import each other. The top floors are what a user calls first.
FLOORS: tuple[tuple[str, ...], ...] = (
    ("arms",),  # the arms' registry: names, colours, what produces an arm's candidates
    ("infra",),  # params, I/O, logging, digests, machine, MLflow
    ("problems", "diffusion"),  # the benchmark problems (CasADi and torch); the DDPM core (knows no problem)
    ("solving",),  # NLP solves over worker processes
    ("dataset",),  # the data step: instances, optima, ground-truth V curves
    ("modeling",),  # the models step: training, model files, candidates
    ("online",),  # one instance at a time; projection
    ("evaluation",),  # the tables step: Tables 1-3 and their intervals
    ("report",),  # the report step
    ("cli", "estimate"),  # the entry points: `trajdiff solve`, `python -m trajdiff.estimate`
    ("__main__",),  # `python -m trajdiff`: the cli
)
FLOOR = {unit: i for i, units in enumerate(FLOORS) for unit in units}
MARK_START, MARK_END = "<!-- layers:start -->", "<!-- layers:end -->"


def module_name(path: Path, root: Path = PACKAGE_DIR) -> str:
    """'trajdiff.solving.pool' for src/trajdiff/solving/pool.py ('trajdiff.solving' for its __init__.py)."""
    parts = ("trajdiff", *path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit_of(module: str) -> str | None:
    """The package (or top-level module) a dotted module belongs to: 'solving' for trajdiff.solving.pool."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "trajdiff" else None


def import_graph(root: Path = PACKAGE_DIR) -> dict[str, set[str]]:
    """module -> the trajdiff modules it imports anywhere in its file (function-level imports included).

    `from pkg import name` counts as an import of pkg.name where that is a module, else of pkg.
    """
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.split(".")[0] == "trajdiff")
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "trajdiff":
                names = [f"{node.module}.{a.name}" for a in node.names]
                deps.update([n for n in names if n in files] or [node.module])
        graph[mod] = {d for d in deps if d != mod and d in files}
    return graph


def rule_breaks(graph: dict[str, set[str]]) -> list[str]:
    """Every import against FLOORS, as 'a -> b (why)'."""
    out = []
    for mod, deps in sorted(graph.items()):
        a = unit_of(mod)
        for dep in sorted(deps):
            b = unit_of(dep)
            if a is None or b is None or a == b:
                continue
            if a not in FLOOR or b not in FLOOR:
                out.append(f"{mod} -> {dep} (a package without a floor in FLOORS)")
            elif FLOOR[b] >= FLOOR[a]:
                out.append(f"{mod} -> {dep} ({b} is not below {a})")
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles between modules (package __init__ -> its own modules excluded), one path each."""
    found, state = [], {}

    def visit(mod: str, path: list[str]) -> None:
        state[mod] = "open"
        for dep in sorted(graph.get(mod, ())):
            if mod == dep.rsplit(".", 1)[0]:
                continue  # a package's __init__ naming its own module is not a circle
            if state.get(dep) == "open":
                found.append(path[path.index(dep) :] + [dep])
            elif dep not in state:
                visit(dep, [*path, dep])
        state[mod] = "done"

    for mod in sorted(graph):
        if mod not in state:
            visit(mod, [mod])
    return found


def unit_edges(graph: dict[str, set[str]]) -> Counter:
    """(importing unit, imported unit) -> number of module-level import edges between them."""
    edges = Counter()
    for mod, deps in graph.items():
        for dep in deps:
            a, b = unit_of(mod), unit_of(dep)
            if a and b and a != b:
                edges[a, b] += 1
    return edges


def mermaid(graph: dict[str, set[str]]) -> str:
    """The packages as a Mermaid flowchart, one row per floor (top floor first), an arrow per importing pair."""
    lines = ["```mermaid", "flowchart TB"]
    for i in reversed(range(len(FLOORS))):
        units = [u for u in FLOORS[i] if u in {unit_of(m) for m in graph}]
        if units:
            lines.append(f"  subgraph floor{i} [ ]")
            lines += [f"    {u.strip('_')}[{u}]" for u in units]
            lines.append("  end")
    for (a, b), n in sorted(unit_edges(graph).items()):
        lines.append(f"  {a.strip('_')} -->|{n}| {b.strip('_')}")
    lines.append("```")
    return "\n".join(lines)


def rewrite_doc(doc: Path, graph: dict[str, set[str]]) -> bool:
    """Replace the block between the layers markers in `doc` with the diagram; True when the text changed."""
    text = doc.read_text()
    if MARK_START not in text or MARK_END not in text:
        raise SystemExit(f"{doc}: no {MARK_START} ... {MARK_END} block to rewrite")
    head, rest = text.split(MARK_START, 1)
    new = f"{head}{MARK_START}\n{mermaid(graph)}\n{MARK_END}{rest.split(MARK_END, 1)[1]}"
    if new != text:
        doc.write_text(new)
    return new != text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--doc", type=Path, default=PACKAGE_DIR.parents[1] / "docs" / "architecture.md")
    args = parser.parse_args(argv)
    setup_logging()
    graph = import_graph()
    breaks = rule_breaks(graph) + [" -> ".join(c) + " (circle)" for c in cycles(graph)]
    for line in breaks:
        logger.error("against the rule: %s", line)
    logger.info("%s: %s", args.doc, "rewritten" if rewrite_doc(args.doc, graph) else "up to date")
    return 1 if breaks else 0


if __name__ == "__main__":
    raise SystemExit(main())
