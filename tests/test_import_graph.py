"""The package's module-level import graph (read with ``ast``, nothing imported): no cycle through the registry.

``moedrive.registry`` is imported by every part module to register parts; it must import none of them (the
built-in parts are declared in ``moedrive.parts``, which the registry loads by name like a plugin).
"""

from __future__ import annotations

import ast
from pathlib import Path

import moedrive

ROOT = Path(moedrive.__file__).parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _module_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """Imports executed when the module is imported: top level, in try/with/if bodies, not in functions,
    classes' methods or ``if TYPE_CHECKING:`` blocks."""
    found: list[ast.Import | ast.ImportFrom] = []
    stack: list[ast.stmt] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node):
                stack += node.body
            stack += node.orelse
        elif isinstance(node, ast.Try):
            stack += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
        elif isinstance(node, ast.With):
            stack += node.body
        elif isinstance(node, ast.ClassDef):  # a class body runs at import; its methods do not
            stack += [s for s in node.body if not isinstance(s, ast.FunctionDef | ast.AsyncFunctionDef)]
    return found


def import_graph() -> dict[str, set[str]]:
    """moedrive module -> the moedrive modules its import runs (parent packages of each target included)."""
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        targets: set[str] = set()
        for node in _module_level_imports(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    package = name if is_package else name.rpartition(".")[0]
                    for _ in range(node.level - 1):
                        package = package.rpartition(".")[0]
                    base = f"{package}.{base}" if base else package
                candidates = [base] + [f"{base}.{alias.name}" for alias in node.names]
            for candidate in candidates:
                if candidate in modules:
                    targets.add(candidate)
        for target in list(targets):  # importing a.b.c runs a/__init__ and a/b/__init__ first
            parts = target.split(".")
            targets.update(
                ".".join(parts[:i]) for i in range(1, len(parts)) if ".".join(parts[:i]) in modules
            )
        targets.discard(name)
        graph[name] = targets
    return graph


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for nxt in graph.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def test_the_graph_sees_known_edges():
    graph = import_graph()
    assert "moedrive.registry" in graph["moedrive.models.routers"]  # a part module registers its parts
    assert "moedrive.models.experts.gru" in graph["moedrive.models.experts.lora"]
    assert (
        "moedrive.models" in graph["moedrive.models.experts.lora"]
    )  # parent packages of an imported module count


def test_the_built_in_declarations_import_no_part_module():
    """moedrive.parts declares the built-ins by ``module:Class`` (imported when built): listing stays torch-free."""
    from_parts = reachable(import_graph(), "moedrive.parts")
    assert not {
        m for m in from_parts if m.startswith(("moedrive.models.", "moedrive.data.", "moedrive.training"))
    }


def test_no_cycle_between_the_registry_and_the_model_modules():
    graph = import_graph()
    from_registry = reachable(graph, "moedrive.registry")
    assert not {m for m in from_registry if m == "moedrive.models" or m.startswith("moedrive.models.")}
    assert "moedrive.registry" not in from_registry  # no cycle through the registry at all
    assert "moedrive.parts" not in from_registry
    # the registry's strongly connected component is itself: nothing that imports it is imported back
    on_cycle = sorted(m for m in graph if "moedrive.registry" in reachable(graph, m) and m in from_registry)
    assert on_cycle == [], f"modules on an import cycle with moedrive.registry: {on_cycle}"
