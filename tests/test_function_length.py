"""No function in the package is longer than MAX_LINES: a long function is split along its
real phases, each with a name that says what it does."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "vstrong"
MAX_LINES = 80

#: "module path relative to src/vstrong:function name" -> why it may stay longer. Keep this
#: empty: an entry is a debt with its reason, not a permission.
ALLOWED: dict[str, str] = {}


def long_functions(root: Path, max_lines: int) -> list[tuple[str, int]]:
    """("path:line:name", lines) of every function (methods and nested functions too) of
    the modules under ``root`` longer than ``max_lines``, from its ``def`` line to its
    last line (docstring included: help text is part of what a reader has to take in)."""
    found = []
    for path in sorted(root.rglob("*.py")):
        for node in _nodes(path, path.stat().st_mtime_ns):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                assert node.end_lineno is not None
                lines = node.end_lineno - node.lineno + 1
                if lines > max_lines:
                    rel = path.relative_to(root).as_posix()
                    found.append((f"{rel}:{node.lineno}:{node.name}", lines))
    return found


@functools.cache
def _nodes(path: Path, mtime_ns: int) -> list[ast.AST]:
    # Parsed once per file version: several tests walk the whole package.
    return list(ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))))


def _key(where: str) -> str:
    rel, _, name = where.split(":")
    return f"{rel}:{name}"


def test_no_function_is_longer_than_the_limit() -> None:
    too_long = [(w, n) for w, n in long_functions(PACKAGE, MAX_LINES) if _key(w) not in ALLOWED]
    listing = "\n".join(f"  {w}: {n} lines" for w, n in too_long)
    assert not too_long, f"functions over {MAX_LINES} lines (split them by phase):\n{listing}"


def test_allow_list_names_functions_that_are_still_long() -> None:
    # An entry whose function was split (or renamed) is stale and would hide a new one.
    present = {_key(w) for w, _ in long_functions(PACKAGE, MAX_LINES)}
    stale = sorted(set(ALLOWED) - present)
    assert not stale, f"allow-list entries no longer over {MAX_LINES} lines: {stale}"


def test_the_measure_counts_nested_and_decorated_functions(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(79))
    (tmp_path / "m.py").write_text(
        "def short():\n    pass\n\n\n"
        f"def exactly_80():\n{body}\n\n\n"
        "class C:\n"
        "    @staticmethod\n"
        "    def method():\n"
        "        def inner():\n" + "\n".join(f"            y{i} = {i}" for i in range(80)) + "\n"
    )
    found = dict(long_functions(tmp_path, MAX_LINES))
    # exactly_80 (lines 5-84) is at the limit; inner spans 90-170, method 89-170.
    assert set(found) == {"m.py:89:method", "m.py:90:inner"}
    assert found["m.py:90:inner"] == 81 and found["m.py:89:method"] == 82


@pytest.mark.parametrize("limit", [0, 1])
def test_every_function_is_seen_at_a_tiny_limit(limit: int) -> None:
    # The walk reaches the whole package: at a limit of 0 or 1 line nearly every
    # function is listed, methods of classes included.
    names = {w.rsplit(":", 1)[1] for w, _ in long_functions(PACKAGE, limit)}
    assert {"import_rosbag", "accumulate", "generate_world"} <= names
