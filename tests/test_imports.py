"""The shape of the code: no import cycles, and a core engine that imports only numpy.

Every import counts, wherever it stands: at module level, inside a function, or under
``if TYPE_CHECKING:`` (a cycle that closes only for the type checker is still a cycle in the
design). Read from the source with ``ast``, so nothing is imported to check it.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("app", "engine")
#: What the core engine may import besides itself and the standard library. llvmlite is
#: numba's own code generator (a dependency numba installs and cannot run without):
#: engine/kernels.py uses its IR builder for the prefetch intrinsic, only where numba is.
CORE_ENGINE_ALLOWED = {"numpy", "numba", "llvmlite"}


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            modules[name] = path
    return modules


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Every module name ``name`` imports (ours resolved to the module, others as given)."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                found.add(submodule if submodule in modules else source)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: {target for target in _imports(name, path, modules) if target in modules and target != name}
            for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, components, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter[0]
                    counter[0] += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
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
                    components.append(sorted(component))
    return components


def test_the_checker_finds_a_cycle_and_resolves_relative_imports():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    modules = {"pkg": Path("pkg/__init__.py"), "pkg.x": Path("pkg/x.py"), "pkg.y": Path("pkg/y.py")}
    source = REPO / "tests" / "_import_probe.py"
    source.write_text("from . import y\nfrom .y import thing\ndef f():\n    import pkg.x\n")
    try:
        assert _imports("pkg.z", source, modules) == {"pkg.y", "pkg.x"}
    finally:
        source.unlink()


def test_no_import_cycles_anywhere():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles (module-level, function-level or TYPE_CHECKING):\n" + "\n".join(
        " <-> ".join(cycle) for cycle in cycles)


def test_the_engine_never_imports_the_app():
    graph = _graph()
    offenders = {name: sorted(t for t in targets if t.split(".")[0] == "app")
                 for name, targets in graph.items() if name.split(".")[0] == "engine"}
    assert not {name: targets for name, targets in offenders.items() if targets}


def test_the_core_engine_imports_only_numpy_and_the_standard_library():
    modules = _modules()
    stdlib = set(sys.stdlib_module_names)
    offenders = {}
    for name, path in modules.items():
        if not name.startswith("engine") or name.startswith("engine.paper"):
            continue
        foreign = {target.split(".")[0] for target in _imports(name, path, modules)} - stdlib - {"engine"}
        if foreign - CORE_ENGINE_ALLOWED:
            offenders[name] = sorted(foreign - CORE_ENGINE_ALLOWED)
        inner = {target for target in _imports(name, path, modules) if target.startswith("engine.paper")}
        if inner:
            offenders[name] = sorted(inner)
    assert not offenders, f"the core engine imports more than numpy: {offenders}"
