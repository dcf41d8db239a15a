"""The layer table of docs/architecture.md holds for every module of src/vstrong.

The table (the code block under "## Layers") is read from the document itself, so a layer
added there is checked at once, and a package missing from it fails here until it is
placed. Every import statement counts, including the ones inside functions (the CLI and
the heavy optional parts import lazily) and under ``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "vstrong"
DOC = ROOT / "docs" / "architecture.md"

_ENTRY = re.compile(r"[a-z_][a-z0-9_]*(/|\.py)")


def layers_from_doc(text: str) -> list[str]:
    """Layer names in order (``utils``, ``geometry``, ..., ``losses``, ``cli``) from the
    code block under the "## Layers" heading; a line may name several (``a/, b/``)."""
    section = text.split("\n## Layers", 1)[1]
    block = section.split("```", 2)[1]
    names: list[str] = []
    for line in block.splitlines()[1:]:  # [0] is the rest of the fence line
        for token in line.replace(",", " ").split():
            if not _ENTRY.fullmatch(token):
                break  # the description starts
            names.append(token.removesuffix("/").removesuffix(".py"))
    return names


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module) of every vstrong import in a module's syntax tree; for
    ``from vstrong.x import y`` both ``vstrong.x`` and ``vstrong.x.y`` (y may be a module)."""
    package = module if is_package else module.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            found += [(node.lineno, f"{target}.{a.name}") for a in node.names]
    return [(line, m) for line, m in found if m == "vstrong" or m.startswith("vstrong.")]


def _layer_of(module: str, layers: list[str]) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in layers else None


def test_the_doc_lists_the_layers():
    layers = layers_from_doc(DOC.read_text())
    assert layers[:3] == ["utils", "geometry", "logs"]
    assert "losses" in layers and layers[-1] == "cli"
    assert len(set(layers)) == len(layers)


def test_doc_parser_reads_several_names_on_a_line():
    text = "x\n## Layers\n\nabove\n\n```\nutils/   a b/ c\nruntime/, ros1/   live\ncli/\n```\n"
    assert layers_from_doc(text) == ["utils", "runtime", "ros1", "cli"]


def test_every_package_is_in_the_layer_table():
    layers = layers_from_doc(DOC.read_text())
    tops = {
        p.name if p.is_dir() else p.stem
        for p in PACKAGE.iterdir()
        if (p.is_dir() and (p / "__init__.py").is_file())
        or (p.suffix == ".py" and p.name != "__init__.py")
    }
    missing = sorted(tops - set(layers))
    assert not missing, f"add {missing} to the layer table of docs/architecture.md"


def test_no_module_imports_from_a_layer_below_it():
    layers = layers_from_doc(DOC.read_text())
    rank = {name: i for i, name in enumerate(layers)}
    bad: list[str] = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        own = _layer_of(module, layers)
        if own is None:
            continue  # the package root, or a package the test above reports
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for line, target in _imported(tree, module, path.name == "__init__.py"):
            other = _layer_of(target, layers)
            if other is not None and rank[other] > rank[own]:
                rel = path.relative_to(ROOT)
                bad.append(f"{rel}:{line}: {own}/ imports {target} ({other}/ is below it)")
    assert not bad, "\n".join(bad)


def test_the_import_scanner_sees_lazy_relative_and_from_imports():
    src = (
        "from . import sibling\n"
        "from ..training import trainer\n"
        "import vstrong.models.decoder\n"
        "def f():\n"
        "    from vstrong import cli\n"
    )
    got = {m for _, m in _imported(ast.parse(src), "vstrong.planning.cost", False)}
    assert {
        "vstrong.planning.sibling",
        "vstrong.training.trainer",
        "vstrong.models.decoder",
        "vstrong.cli",
    } <= got


# What the table says of planning/ beyond its rank: no perception code, so the planner
# can run on any costmap (and costmap/ pulls no perception module in at import time).
PERCEPTION = ("models", "labels", "training", "inference")


def test_planning_imports_no_perception_code_anywhere():
    bad = []
    for path in sorted((PACKAGE / "planning").rglob("*.py")):
        module = _module_name(path)
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for line, target in _imported(tree, module, path.name == "__init__.py"):
            if target.split(".")[1:2] and target.split(".")[1] in PERCEPTION:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {target}")
    assert not bad, "\n".join(bad)


@pytest.mark.slow
def test_planning_imports_no_perception_code():
    banned = [["vstrong", p] for p in PERCEPTION]
    code = (
        "import sys, vstrong.planning, vstrong.costmap; "
        f"bad = [m for m in sys.modules if m.split('.')[:2] in {banned}]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
