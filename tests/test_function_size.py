"""Functions a reader can hold in their head: none in src/ over 60 lines or 12 parameters."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
MAX_LINES = 60  # the def line to the last line, docstring included
MAX_PARAMS = 12  # positional and keyword parameters, self / cls not counted (*args, **kwargs not counted)
MAX_LONG = 0  # functions allowed over either limit


def long_functions(root: Path = SRC) -> list[tuple[str, str, int, int]]:
    """(file, function, lines, parameters) of every function under root over MAX_LINES or MAX_PARAMS."""
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines, a = node.end_lineno - node.lineno + 1, node.args
                params = len(a.args) + len(a.kwonlyargs) + len(a.posonlyargs)
                if a.args and a.args[0].arg in ("self", "cls"):
                    params -= 1
                if lines > MAX_LINES or params > MAX_PARAMS:
                    out.append((str(path.relative_to(root)), node.name, lines, params))
    return out


def test_no_function_over_60_lines_or_12_parameters():
    long = long_functions()
    listing = "\n".join(f"  {f} {name}: {n} lines, {k} parameters" for f, name, n, k in long)
    assert len(long) <= MAX_LONG, f"{len(long)} functions over {MAX_LINES} lines or {MAX_PARAMS} parameters:\n{listing}"


def test_the_check_counts_lines_and_parameters(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(59))
    (tmp_path / "m.py").write_text(
        f"def ok(a):\n{body}\n\n"  # 60 lines
        f"def long(a):\n{body}\n    return a\n\n"  # 61 lines
        "def wide(a, b, c, d, e, f, g, h, i, j, k, *, l, m, **kw):\n    pass\n\n"  # 13 parameters
        "class C:\n    def method(self, a, b, c, d, e, f, g, h, i, j, k, l):\n        pass\n"  # 12 without self
    )
    assert [(name, n, k) for _, name, n, k in long_functions(tmp_path)] == [("long", 61, 1), ("wide", 2, 13)]
