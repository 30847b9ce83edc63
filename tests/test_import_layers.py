"""Layers point one way (docs/architecture.md): cli -> paper -> train / bench -> reports
-> protocols -> models -> datasets, and no module imports itself back through others.

Every ``import`` counts, at module level or inside a function: a lazy import is still a
dependency. Read with the standard library's ``ast``; nothing is imported.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
# lower number: lower layer; bench and train are one layer (each uses the other's leaves)
RANK = {
    "datasets": 0, "models": 1, "protocols": 2, "reports": 3, "bench": 4, "train": 4,
    "paper": 5, "cli": 6, "api": 6,
}  # fmt: skip
LEAVES = ("trajbench.atomic",)  # anyone may import them; they import no trajbench module
# ``trajbench/__init__`` re-exports ``trajbench.api`` on first attribute access (inside
# ``__getattr__``), so that ``import trajbench`` stays cheap; importing the package (for
# ``__version__``) does not load the api, so its edges are not dependencies of anyone.
LAZY_FACE = "trajbench"


def modules(src: Path) -> dict[str, Path]:
    out = {}
    for path in sorted((src / "trajbench").rglob("*.py")):
        parts = path.relative_to(src).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(name: str, path: Path, known: Mapping[str, Path]) -> Iterator[tuple[str, int]]:
    """(imported trajbench module, line) for every import statement of the file."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            for alias in node.names:
                full = f"{module}.{alias.name}"
                yield (full if full in known else module), node.lineno


def import_graph(src: Path) -> dict[str, dict[str, int]]:
    """Module -> {imported trajbench module: first line}."""
    known = modules(src)
    graph: dict[str, dict[str, int]] = {}
    for name, path in known.items():
        edges: dict[str, int] = {}
        if name != LAZY_FACE:
            for target, line in _imports(name, path, known):
                if target in known and target != name:
                    edges.setdefault(target, line)
        graph[name] = edges
    return graph


def layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in RANK else None


def upward_imports(graph: Mapping[str, Mapping[str, int]]) -> list[str]:
    found = []
    for module, edges in sorted(graph.items()):
        for target, line in sorted(edges.items()):
            if module in LEAVES:
                found.append(f"{module}:{line} imports {target}; a leaf imports nothing")
                continue
            a, b = layer(module), layer(target)
            if a is not None and b is not None and RANK[b] > RANK[a]:
                found.append(f"{module}:{line} imports {target} (layer {b} is above {a})")
    return found


def cycles(graph: Mapping[str, Mapping[str, int]]) -> list[list[str]]:
    """The import circles: strongly connected groups of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_layer_imports_a_higher_one() -> None:
    assert upward_imports(import_graph(SRC)) == []


def test_no_import_circles() -> None:
    assert cycles(import_graph(SRC)) == []


def _tree(tmp_path: Path, files: Mapping[str, str]) -> Path:
    for rel, text in files.items():
        path = tmp_path / "trajbench" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path


@pytest.mark.parametrize("statement", [
    "from trajbench.cli.args import unique",
    "def f():\n    from trajbench.cli import args\n",  # a lazy import counts
    "from ..cli import args",
])  # fmt: skip
def test_an_upward_import_is_found(tmp_path: Path, statement: str) -> None:
    src = _tree(tmp_path, {
        "__init__.py": "", "cli/__init__.py": "", "cli/args.py": "",
        "bench/__init__.py": "", "bench/run_eval.py": statement,
    })  # fmt: skip
    (found,) = upward_imports(import_graph(src))
    assert found.startswith("trajbench.bench.run_eval:") and "trajbench.cli" in found


def test_a_circle_is_found(tmp_path: Path) -> None:
    src = _tree(tmp_path, {
        "__init__.py": "", "paper/__init__.py": "",
        "paper/a.py": "def f():\n    from trajbench.paper import b\n",
        "paper/b.py": "from trajbench.paper.a import f\n",
        "paper/c.py": "from trajbench.paper import a\n",
    })  # fmt: skip
    assert cycles(import_graph(src)) == [["trajbench.paper.a", "trajbench.paper.b"]]
    assert upward_imports(import_graph(src)) == []
