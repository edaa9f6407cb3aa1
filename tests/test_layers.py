"""The library's layout: packages by pipeline step, imports only down the floors, no circle, no private import."""

from __future__ import annotations

import ast
from pathlib import Path

from trajdiff.infra.layers import (
    MARK_END,
    MARK_START,
    PACKAGE_DIR,
    cycles,
    import_graph,
    mermaid,
    module_name,
    rule_breaks,
)

DOC = PACKAGE_DIR.parents[1] / "docs" / "architecture.md"


def test_no_import_runs_up_a_floor_or_across_one():
    assert rule_breaks(import_graph()) == []


def test_no_import_circle_between_modules():
    assert cycles(import_graph()) == []


def test_the_diagram_in_docs_is_the_one_the_imports_give():
    text = DOC.read_text()
    block = text.split(MARK_START, 1)[1].split(MARK_END, 1)[0].strip()
    assert block == mermaid(import_graph()), "run `python -m trajdiff.infra.layers` and commit docs/architecture.md"


def test_the_top_level_keeps_at_most_six_modules_and_every_other_sits_in_a_step_package():
    top = sorted(p.name for p in PACKAGE_DIR.glob("*.py"))
    assert len(top) <= 6, top
    assert top == ["__init__.py", "__main__.py", "arms.py", "cli.py", "estimate.py"]
    for pkg in (p for p in PACKAGE_DIR.iterdir() if p.is_dir() and p.name != "__pycache__"):
        init = pkg / "__init__.py"
        assert init.exists(), f"{pkg.name}/ is not a package"
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and "\n" not in doc.strip(), f"{pkg.name}/__init__.py needs a one-line docstring"


def test_no_module_is_named_with_another_modules_name_as_its_prefix():
    names = sorted({p.stem for p in PACKAGE_DIR.rglob("*.py") if not p.stem.startswith("__")})
    clashes = [(a, b) for a in names for b in names if a != b and b.startswith(a)]
    assert clashes == []


def private_imports(root: Path) -> list[str]:
    """'module: from x import _name' for every import of a private name from another module under root."""
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "trajdiff":
                out += [
                    f"{module_name(path, root)}: from {node.module} import {a.name}"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")
                ]
    return out


def test_no_module_takes_a_private_name_of_another():
    assert private_imports(PACKAGE_DIR) == []


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "trajdiff"
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def test_the_checks_catch_an_upward_import_a_circle_and_a_private_import(tmp_path):
    root = _package(
        tmp_path,
        {
            "__init__.py": "",
            "problems/__init__.py": "",
            "problems/a.py": "def f():\n    from trajdiff.report.b import g\n",  # inside a function: still counted
            "problems/c.py": "from trajdiff.problems.d import x\n",
            "problems/d.py": "from trajdiff.problems.c import _y\n",
            "diffusion/__init__.py": "from trajdiff.problems import a\n",  # one floor, two packages
            "report/__init__.py": "",
            "report/b.py": "from trajdiff.problems.a import f\n",
        },
    )
    graph = import_graph(root)
    assert rule_breaks(graph) == [
        "trajdiff.diffusion -> trajdiff.problems.a (problems is not below diffusion)",
        "trajdiff.problems.a -> trajdiff.report.b (report is not below problems)",
    ]
    assert sorted(map(tuple, cycles(graph))) == [
        ("trajdiff.problems.a", "trajdiff.report.b", "trajdiff.problems.a"),
        ("trajdiff.problems.c", "trajdiff.problems.d", "trajdiff.problems.c"),
    ]
    assert private_imports(root) == ["trajdiff.problems.d: from trajdiff.problems.c import _y"]
