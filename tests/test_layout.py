"""The house's size rules, read from the source: no product function over 80 lines, no module over 600.
The functions and modules still to split are named here, so the lists can only shrink."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("tasknet_edge", "cli", "export", "benchmarks")
MAX_FUNCTION_LINES, MAX_MODULE_LINES = 80, 600


def sources() -> list[Path]:
    return sorted(p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py"))


def test_no_product_function_over_80_lines():
    long = set()
    for path in sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES:
                    long.add((path.relative_to(ROOT).as_posix(), node.name))
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {sorted(long)}"


def test_no_product_module_over_600_lines():
    long = {p.relative_to(ROOT).as_posix() for p in sources() if len(p.read_text().splitlines()) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {sorted(long)}"


def test_message_kinds_are_named_only_by_their_module():
    """A message kind is a class (codec/message.py); nothing else spells one's name to compare with it."""
    outside = [p.relative_to(ROOT).as_posix() for p in sources()
               if p != ROOT / "tasknet_edge" / "codec" / "message.py" and '"categorical"' in p.read_text()]
    assert outside == []

