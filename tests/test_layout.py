"""The package shows its architecture (docs/architecture.md section 2): layers as packages, no
library module importing the CLI, no import cycle between modules, no file over about 600 lines,
nothing that reads outside the checkout."""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

PKG = ROOT / "cosim"
LAYERS = ("fmi", "model", "engine", "analysis", "doe", "correlation", "prediction", "testbench", "interop",
          "verification")
MAX_LINES = 620  # "about 600"


def _module(path: Path) -> str:
    name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    return name[: -len(".__init__")] if name.endswith(".__init__") else name


def _imports(path: Path, top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for n in nodes:
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("cosim"):
            out.add(n.module)
        elif isinstance(n, ast.Import):
            out |= {a.name for a in n.names if a.name.startswith("cosim")}
    return out


def test_one_package_per_layer():
    for layer in LAYERS:
        assert (PKG / layer / "__init__.py").is_file(), layer
    flat = sorted(p.name for p in PKG.glob("*.py"))
    assert flat == ["__init__.py", "__main__.py", "cli.py", "errors.py", "pipeline.py"], flat


def test_no_library_module_imports_the_cli():
    for path in PKG.rglob("*.py"):
        if path.name in ("cli.py", "__main__.py"):
            continue
        assert "cosim.cli" not in _imports(path, top_level_only=False), path


def test_no_import_cycle_between_modules():
    graph = {_module(p): _imports(p, top_level_only=True) for p in PKG.rglob("*.py")}
    state: dict[str, int] = {}

    def visit(u: str, stack: list[str]) -> None:
        state[u] = 1
        stack.append(u)
        for v in graph.get(u, ()):
            if v in graph:
                assert state.get(v) != 1, " -> ".join(stack[stack.index(v):] + [v])
                if not state.get(v):
                    visit(v, stack)
        stack.pop()
        state[u] = 2

    for m in graph:
        if not state.get(m):
            visit(m, [])


def test_no_file_over_about_600_lines():
    for path in list(PKG.rglob("*.py")) + list((ROOT / "fmus_src").glob("*.py")):
        n = len(path.read_text().splitlines())
        assert n <= MAX_LINES, (path, n)


def test_nothing_refers_outside_the_checkout():
    outside = ("../" + "shared", "DESIGN" + ".md")  # written in two parts so that this file passes its own test
    files = [*PKG.rglob("*.py"), *(ROOT / "tests").glob("*.py"), *(ROOT / "docs").rglob("*.md"), ROOT / "README.md"]
    for path in files:
        text = path.read_text()
        assert not any(o in text for o in outside), path
