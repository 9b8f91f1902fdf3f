"""The longest functions of the apps and the run layer: ``python scripts/longest_functions.py [N]``."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "torchcoadapt"
FLOORS = ("model", "engines", "records", "config", "learning", "studies")
"""Floors below the run layer: not held to the apps' limit."""


def _direct_functions(node: ast.AST) -> list[ast.FunctionDef | ast.AsyncFunctionDef]:
    """The functions defined in ``node``'s body, not those inside them."""
    found = []
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
            found.append(child)
        else:
            found.extend(_direct_functions(child))
    return found


def _own_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """A function's lines from its ``def`` to its end, less its docstring and the functions defined
    inside it (each of those counts on its own)."""
    lines = node.end_lineno - node.lineno + 1
    body = node.body
    first = body[0] if body else None
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
    ):
        lines -= first.end_lineno - first.lineno + 1
    return lines - sum(f.end_lineno - f.lineno + 1 for f in _direct_functions(node))


def functions(root: Path = ROOT) -> list[tuple[int, str]]:
    """(lines, "path:function") of every function of the apps and the run layer, longest first; a
    function defined inside another (a route of a web app) counts on its own, not in its parent."""
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] in FLOORS:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                found.append((_own_lines(node), f"{rel}:{node.name}"))
    return sorted(found, reverse=True)


if __name__ == "__main__":
    for n, name in functions()[: int(sys.argv[1]) if len(sys.argv) > 1 else 10]:
        print(f"{n:4d}  {name}")
