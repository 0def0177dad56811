"""The layout README's source tree shows (issue 30): each folder imports only folders below it
in that list, and no modules import each other in a cycle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
ANYWHERE = {"capa", "capa.gym_hook"}  # the package itself: its version, and the hook `import capa` runs


def _layers() -> list[str]:
    """The README tree's folders, top to bottom, as module prefixes ("capa.serve", ...)."""
    text = (ROOT / "README.md").read_text()
    block = text[text.index("## The source tree") :].split("```")[1]
    layers = []
    for line in block.splitlines():
        for path in re.findall(r"src/capa/[\w./]*|(?<=, )\w+/", line.split("  ")[0]):
            name = path.removeprefix("src/").rstrip("/").removesuffix(".py").replace("/", ".")
            layers.append(name if name.startswith("capa") else f"capa.{name}")
    return layers


def _modules() -> dict[str, Path]:
    found = {}
    for path in SRC.rglob("*.py"):
        name = ".".join(path.relative_to(SRC).with_suffix("").parts)
        found[name.removesuffix(".__init__")] = path
    return found


def _imports(path: Path, modules: dict[str, Path], top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom) and node.module:
            named = {f"{node.module}.{a.name}" for a in node.names}
            out |= {m for m in {node.module, *named} if m in modules}
    return out


def test_every_folder_imports_only_the_folders_below_it_in_the_readme_tree():
    layers = _layers()
    assert layers[:3] == ["capa.cli", "capa.commands", "capa.serve"] and "capa.core" in layers
    modules = _modules()

    def rank(module: str) -> int | None:
        hits = [i for i, layer in enumerate(layers) if module == layer or module.startswith(layer + ".")]
        return max(hits) if hits else None

    unplaced = [m for m in modules if m not in ANYWHERE and rank(m) is None]
    assert not unplaced, f"modules in no folder of the README tree: {unplaced}"
    upward = []
    for module, path in modules.items():
        for target in _imports(path, modules, top_level_only=False):
            if module in ANYWHERE or target in ANYWHERE:
                continue
            mine, theirs = rank(module), rank(target)
            if mine is not None and theirs is not None and theirs < mine and layers[mine] != "capa.commands":
                upward.append(f"{module} -> {target}")
    assert not upward, upward


def test_no_modules_import_each_other_in_a_cycle():
    modules = _modules()
    graph = {m: _imports(p, modules, top_level_only=True) - {m} for m, p in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, cycles
