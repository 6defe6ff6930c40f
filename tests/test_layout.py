"""The package's shape, read from its source: no import cycle, no private name imported across modules,
no module over 600 lines. (The layers themselves are import-linter's contract in pyproject.toml, which
``make lint`` checks.)"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "jaxmobman"
SCRIPTS = [ROOT / d for d in ("experiments", "benchmarks", "tests")]
MAX_LINES = 600


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, known: dict[str, Path]) -> list[tuple[int, str, str | None]]:
    """(line, imported module, imported name or None) of every import in ``path``, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((node.lineno, sub, None) if sub in known else (node.lineno, node.module, a.name))
    return out


def _graph() -> dict[str, set[str]]:
    known = _modules()
    return {name: {m for _, m, _ in _imports(path, known) if m in known and m != name} for name, path in known.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph``, or None (depth-first search with colours)."""
    colour, stack = dict.fromkeys(graph, 0), []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if colour[nxt] == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if colour[nxt] == 0 and (found := visit(nxt)):
                return found
        colour[node] = 2
        stack.pop()
        return None

    for node in sorted(graph):
        if colour[node] == 0 and (found := visit(node)):
            return found
    return None


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_the_package_has_no_import_cycle():
    """Lazy (function-level) imports count: a cycle through one is still a cycle in the layers. Only
    the applications (the top layer) use the public API at the package root, which imports the
    layers below them."""
    graph = _graph()
    root_importers = sorted(name for name, deps in graph.items() if "jaxmobman" in deps)
    assert [name for name in root_importers if not name.startswith("jaxmobman.apps.")] == []
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"


def test_no_module_imports_another_modules_private_names():
    known = _modules()
    files = list(known.values()) + [p for d in SCRIPTS for p in d.rglob("*.py")]
    found = [
        f"{p.relative_to(ROOT)}:{line}: {module}.{name}"
        for p in files
        for line, module, name in _imports(p, known)
        if name
        and name.startswith("_")
        and not name.startswith("__")
        and module.startswith(("jaxmobman", "benchmarks"))
    ]
    assert found == []


def test_no_module_is_over_600_lines():
    sizes = {name: len(path.read_text().splitlines()) for name, path in _modules().items()}
    assert {name: n for name, n in sizes.items() if n > MAX_LINES} == {}
