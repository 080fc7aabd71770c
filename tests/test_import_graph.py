"""The package's import graph (read with ``ast``, nothing imported): its layers and no cycle.

``moedrive.registry`` is imported by every part module to register parts; it must import none of them (the
built-in parts are declared in ``moedrive.parts``, which the registry loads by name like a plugin). Every module
has a layer (:data:`LAYERS`) and imports, wherever the import is written, only its own layer or lower ones; no
two moedrive modules import each other, directly or around a loop.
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


def _resolve(name: str, is_package: bool, node: ast.ImportFrom) -> str:
    base = node.module or ""
    if node.level:
        package = name if is_package else name.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        base = f"{package}.{base}" if base else package
    return base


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
                base = _resolve(name, is_package, node)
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


# --- the house's layers: every import, at module level or inside a function, points down or sideways ----------

LAYERS: tuple[tuple[str, ...], ...] = (
    # 0: the foundation: contracts, errors, the registry, atomic files and run folders, the checkpoint reader,
    # the config -> plain containers conversion,
    # GEMINUS' subsets, the PID controller
    (
        "moedrive",
        "moedrive.errors",
        "moedrive.types",
        "moedrive.geometry",
        "moedrive.registry",
        "moedrive.runs",
        "moedrive.run_folder",
        "moedrive.checkpoints",
        "moedrive.plain",
        "moedrive.subsets",
        "moedrive.control",
    ),
    ("moedrive.data",),  # 1: datasets, the clip format and its reader
    ("moedrive.models", "moedrive.parts"),  # 2: the parts of a policy, and the built-in parts' declarations
    ("moedrive.training", "moedrive.inference"),  # 3: Lightning training; planning without Lightning
    ("moedrive.evaluation", "moedrive.export"),  # 4: metrics aggregation, tables, figures; export
    ("moedrive.sim",),  # 5: the embedded simulator (drives a Planner, scores with evaluation)
    ("moedrive.pipeline", "moedrive.demo"),  # 6: the stages of an experiment, the demo preset
    ("moedrive.study", "moedrive.agents"),  # 7: the seeds x variants study; the CARLA agent
    (
        "moedrive.cli",
        "moedrive.bench",
        "moedrive.convert",
        "moedrive.testing",
    ),  # 8: entry points, test harness
)
"""Bottom to top: a module may import modules of its own layer or a lower one, never a higher one."""


def layer_of(module: str) -> int | None:
    """The layer of ``module``: that of the longest table entry it is or lies under (the entry ``moedrive``, the
    package's own ``__init__``, holds only itself); None if none."""
    best, found = -1, None
    for index, entries in enumerate(LAYERS):
        for entry in entries:
            under = module.startswith(entry + ".") and entry != "moedrive"
            if (module == entry or under) and len(entry) > best:
                best, found = len(entry), index
    return found


def every_import_edge() -> dict[tuple[str, str], list[str]]:
    """``(importer, imported) -> ["moedrive/x.py:LINE", ...]`` for every import statement anywhere in a module
    (module level, inside functions and methods, under ``if TYPE_CHECKING:``). ``from a.b import c`` points at
    the module ``a.b.c`` when there is one, else at ``a.b``; the parent packages Python also runs are not edges
    (a package's ``__init__`` re-exporting its modules would otherwise close a loop with each of them)."""
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    edges: dict[tuple[str, str], list[str]] = {}

    def target(candidate: str) -> str | None:
        while candidate and candidate not in modules:
            candidate = candidate.rpartition(".")[0]
        return candidate or None

    for name, path in sorted(modules.items()):
        is_package = path.name == "__init__.py"
        where = path.relative_to(ROOT.parent).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found = [target(alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, is_package, node)
                found = [target(f"{base}.{alias.name}") for alias in node.names]
            else:
                continue
            for imported in found:
                if imported is not None and imported != name:
                    edges.setdefault((name, imported), []).append(f"{where}:{node.lineno}")
    return edges


def test_every_module_has_a_layer():
    modules = {m for edge in every_import_edge() for m in edge} | set(import_graph())
    unplaced = sorted(m for m in modules if layer_of(m) is None)
    assert unplaced == [], f"modules in no layer of LAYERS (add them to the table): {unplaced}"


def test_the_layer_table_reads_known_edges():
    edges = every_import_edge()
    assert ("moedrive.models.routers", "moedrive.registry") in edges
    assert ("moedrive.inference", "moedrive.models.policy") in edges  # inside a function counts
    assert layer_of("moedrive.models.experts.gru") == layer_of("moedrive.models") == 2
    assert (
        layer_of("moedrive.cli.main") > layer_of("moedrive.training.module") > layer_of("moedrive.registry")
    )


def test_no_lower_layer_imports_a_higher_one():
    upward = [
        f"{a} (layer {layer_of(a)}) -> {b} (layer {layer_of(b)}) at {', '.join(lines)}"
        for (a, b), lines in sorted(every_import_edge().items())
        if layer_of(a) is not None and layer_of(b) is not None and layer_of(b) > layer_of(a)
    ]
    assert upward == [], "imports that run up the layers:\n" + "\n".join(upward)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_cycle_finder_finds_a_known_loop():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_between_moedrive_modules():
    """Module level and function level alike: a loop of imports is a loop of concepts, wherever it is written."""
    edges = every_import_edge()
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    report = []
    for component in _cycles(graph):
        members = set(component)
        report.append(f"cycle of {len(component)}: {', '.join(component)}")
        report += [
            f"  {a} -> {b} at {', '.join(lines)}"
            for (a, b), lines in sorted(edges.items())
            if a in members and b in members
        ]
    assert report == [], "import cycles:\n" + "\n".join(report)
