"""The import graph of the layout (issue 17 item 4), read from the source with ast.

- pipeline/ (the runtime) imports nothing from operators/, drivers/ or apps/;
- operators/ and drivers/ import nothing from apps/, and not each other;
- no import cycle between modules;
- no operator or driver opens a zenoh session of its own (the adapter's
  ``Node`` opens a machine's one session).

Every import statement counts, also one inside a function or under
``TYPE_CHECKING``: an arrow is an arrow whenever it runs. Modules that are
named by string (the command table, the operator registry) are not imports.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

from tests.support import REPO

PACKAGES = ("pipeline", "operators", "drivers", "apps")
#: what each package may import from the others
ALLOWED = {
    "pipeline": {"pipeline"},
    "operators": {"operators", "pipeline"},
    "drivers": {"drivers", "pipeline"},
    "apps": set(PACKAGES),
}
#: cycles left as they are, each with its reason; the test fails when one is
#: gone too, so that its entry is deleted with the fix
KNOWN_CYCLES: dict[frozenset[str], str] = {}


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module a dotted name is in (``pipeline.keys.prefix`` ->
    ``pipeline.keys``), or None outside the project."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(module: str) -> Iterator[tuple[str, int]]:
    """``(project module, line)`` for every import in ``module``."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (target := _resolve(alias.name)) is not None:
                    yield target, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package
                for _ in range(node.level - 1):
                    parent = parent.rpartition(".")[0]
                base = f"{parent}.{base}" if base else parent
            for alias in node.names:
                # ``from pipeline import keys`` imports the module pipeline.keys
                target = _resolve(f"{base}.{alias.name}")
                if target is None or target == module:
                    target = _resolve(base)
                if target is not None and target != module:
                    yield target, node.lineno


GRAPH = {m: sorted(set(imports(m))) for m in MODULES}


def _where(module: str, line: int) -> str:
    return f"{MODULES[module].relative_to(REPO)}:{line}"


def cycles(graph: dict[str, list[tuple[str, int]]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w, _line in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(frozenset(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_graph_is_read() -> None:
    def targets(m: str) -> set[str]:
        return {t for t, _line in GRAPH[m]}

    # the kinds of import it must judge: ``from x import y`` at the top,
    # ``from package import module``, and an import inside a function only
    assert "pipeline.core" in targets("pipeline.registry")
    assert "pipeline.keys" in targets("operators.forwarder")
    assert "pipeline.adapter" in targets("operators.viewer")  # in _run_live only
    assert len(MODULES) > 40


def test_no_arrow_back_up_and_no_arrow_across() -> None:
    wrong = [
        f"{_where(m, line)}: {m} imports {target}"
        for m, targets in GRAPH.items()
        for target, line in targets
        if target.split(".")[0] not in ALLOWED[m.split(".")[0]]
    ]
    assert wrong == []


def test_no_import_cycle() -> None:
    found = cycles(GRAPH)
    new = [
        " <-> ".join(sorted(c))
        + ": "
        + ", ".join(_where(m, line) for m in sorted(c) for t, line in GRAPH[m] if t in c)
        for c in found
        if c not in KNOWN_CYCLES
    ]
    assert new == []
    assert set(KNOWN_CYCLES) <= set(found), "a known cycle is gone: delete its entry"


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = {"a": [("b", 1)], "b": [("c", 1)], "c": [("a", 1)], "d": [("a", 1)]}
    assert cycles(graph) == [frozenset({"a", "b", "c"})]


def test_no_operator_or_driver_opens_a_session_of_its_own() -> None:
    opened = []
    for m, path in MODULES.items():
        if m.split(".")[0] not in ("operators", "drivers"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "open"
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "zenoh"
            ):
                opened.append(_where(m, node.lineno))
    assert opened == []
