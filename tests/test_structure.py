"""The package's shape: module imports go one way (no cycle), and the base class only adapts SB3."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "sb3_fasttd3"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, modules: set[str]) -> set[str]:
    """:return: The package's modules that ``path`` imports at its top level (``from a.b import c`` names ``a.b.c``
    when that is a module, else ``a.b``)."""
    imported = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sb3_fasttd3"):
            for alias in node.names:
                candidate = f"{node.module}.{alias.name}"
                imported.add(candidate if candidate in modules else node.module)
        elif isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names if alias.name.startswith("sb3_fasttd3")}
    return imported


def test_the_import_graph_is_acyclic():
    paths = {module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph = {name: imported_modules(path, set(paths)) - {name} for name, path in paths.items()}
    # A package's __init__ re-exports its modules: an edge from a module to its own package is not a cycle
    graph = {name: {d for d in deps if not name.startswith(d + ".")} for name, deps in graph.items()}
    state: dict[str, str] = {}

    def visit(name: str, path: list[str]) -> None:
        if state.get(name) == "open":
            raise AssertionError(f"import cycle: {' -> '.join([*path[path.index(name) :], name])}")
        if state.get(name) == "done":
            return
        state[name] = "open"
        for dependency in sorted(graph.get(name, ())):
            visit(dependency, [*path, name])
        state[name] = "done"

    for name in sorted(graph):
        visit(name, [])


def test_the_base_class_adapts_sb3_and_the_losses_live_with_their_algorithms():
    base = PACKAGE / "common" / "off_policy_algorithm.py"
    assert len(base.read_text().splitlines()) <= 400
    methods = {node.name for node in ast.walk(ast.parse(base.read_text())) if isinstance(node, ast.FunctionDef)}
    assert not methods & {"_critic_loss", "_actor_loss", "_target_actions"}
    for algorithm in ("fasttd3/fasttd3.py", "fastsac/fastsac.py"):
        source = (PACKAGE / algorithm).read_text()
        assert "def _critic_loss" in source and "twin_categorical_loss(" in source
