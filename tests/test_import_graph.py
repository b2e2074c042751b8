"""The import graph of every project module, read from the source (AST, so imports inside
functions and string imports count too): no circle among project modules; run time
(matmap, matmap.v1, matmap.client, matmap.service, matmap.mapper) never imports a tool
(matmap.devkit), the torch side (matmap.export) or torch; the client imports nothing of the
server; nobody imports the bare folder names (`service`, `mapper`, `export`, `devkit`).

The one exception is the CLI's composition root, matmap.service.cli: it registers the devkit
and export command groups through plain imports guarded by `except ModuleNotFoundError`, so a
runtime-only install offers `serve` alone. Such guarded imports are allowed there and nowhere
else in run time.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
# folder -> the package it installs as (pyproject.toml / client/pyproject.toml package-dir)
PACKAGE_ROOTS = {
    REPO_ROOT / "client" / "matmap": "matmap",
    REPO_ROOT / "service": "matmap.service",
    REPO_ROOT / "mapper": "matmap.mapper",
    REPO_ROOT / "export": "matmap.export",
    REPO_ROOT / "devkit": "matmap.devkit",
}
RUNTIME = ("matmap.service", "matmap.mapper", "matmap.client", "matmap.v1")
CLIENT_SIDE = ("matmap.client", "matmap.v1")
FORBIDDEN_FOR_RUNTIME = ("matmap.devkit", "matmap.export", "torch", "torchvision")
GUARDED_IMPORTS_ALLOWED = {"matmap.service.cli"}
BARE_NAMES = {"service", "mapper", "export", "devkit"}
# third-party top-level names the light client may import (its distribution's dependencies;
# cv2 only behind `except ImportError`, the codecs extra)
CLIENT_THIRD_PARTY = {"numpy", "grpc", "grpc_health", "google"}
CLIENT_OPTIONAL = {"cv2"}


@dataclass(frozen=True)
class Import:
    module: str     # the imported module (or a name inside it, resolved below)
    line: int
    guarded: bool   # inside `try: ... except ImportError/ModuleNotFoundError`
    string: bool    # __import__("x") / importlib.import_module("x")


def _module_name(path: Path) -> str:
    for root, package in PACKAGE_ROOTS.items():
        if path.is_relative_to(root):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            return ".".join([package, *parts])
    raise AssertionError(path)


def project_modules() -> dict[str, Path]:
    modules = {}
    for root in PACKAGE_ROOTS:
        for path in sorted(root.rglob("*.py")):
            if "__pycache__" not in path.parts:
                modules[_module_name(path)] = path
    return modules


def _catches_import_error(handler: ast.ExceptHandler) -> bool:
    names = handler.type.elts if isinstance(handler.type, ast.Tuple) else [handler.type]
    return any(isinstance(n, ast.Name) and n.id in ("ImportError", "ModuleNotFoundError") for n in names)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(path: Path, module: str) -> list[Import]:
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[Import] = []

    def visit(node: ast.AST, guarded: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            return
        if isinstance(node, ast.Try):
            inner = guarded or any(_catches_import_error(h) for h in node.handlers)
            for child in node.body:
                visit(child, inner)
            for child in [*node.handlers, *node.orelse, *node.finalbody]:
                visit(child, guarded)
            return
        if isinstance(node, ast.Import):
            found.extend(Import(alias.name, node.lineno, guarded, False) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from a import b`: b's module if b is one (resolved later), else a; never a as well,
            # since importing a submodule runs its package first without being a circle.
            found.extend(Import(target if alias.name == "*" else f"{target}.{alias.name}", node.lineno, guarded,
                                False) for alias in node.names)
        elif isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
            if name in ("__import__", "import_module") and node.args:
                arg = node.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    found.append(Import(arg.value, node.lineno, guarded, True))
                else:
                    found.append(Import("<dynamic>", node.lineno, guarded, True))
        for child in ast.iter_child_nodes(node):
            visit(child, guarded)

    visit(tree, False)
    return found


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module an imported name lands in (`from a import b`: a.b if it is a module, else a)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@pytest.fixture(scope="module")
def graph() -> dict[str, dict[str, list[Import]]]:
    """module -> {imported project module or external top-level name -> imports}."""
    modules = project_modules()
    edges: dict[str, dict[str, list[Import]]] = {}
    for module, path in modules.items():
        out: dict[str, list[Import]] = {}
        for imp in imports_of(path, module):
            target = _resolve(imp.module, modules) or imp.module
            if target != module:
                out.setdefault(target, []).append(imp)
        edges[module] = out
    return edges


def _cycles(graph: dict[str, dict[str, list[Import]]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each as one cycle path."""
    nodes = set(graph)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in nodes:
                continue
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(nodes):
        if v not in index:
            strongconnect(v)
    return components


def _cycle_path(component: list[str], graph) -> str:
    """One concrete circle through the component, with the import lines: a -> b (line) -> ... -> a."""
    members = set(component)
    start = component[0]
    path, seen = [start], {start}
    while True:
        here = path[-1]
        nxt = sorted(w for w in graph[here] if w in members)
        back = [w for w in nxt if w == start]
        if back and len(path) > 1:
            path.append(start)
            break
        fresh = [w for w in nxt if w not in seen]
        if not fresh:
            path.append(start if start in nxt else nxt[0])
            break
        path.append(fresh[0])
        seen.add(fresh[0])
    steps = [f"{a} -> {b} (line {graph[a][b][0].line})" for a, b in zip(path, path[1:])]
    return "; ".join(steps)


def test_the_scan_sees_every_package_and_string_imports(graph):
    assert {m.split(".")[1] for m in graph if m.count(".") >= 1} >= {"service", "mapper", "export", "devkit",
                                                                       "client", "v1"}
    probe = ("import importlib\n__import__('matmap.export.cli')\nimportlib.import_module('matmap.devkit.demo')\n"
             "try:\n    import cv2\nexcept ImportError:\n    cv2 = None\n")
    path = REPO_ROOT / "tests" / ".probe_module.py"
    try:
        path.write_text(probe)
        found = imports_of(path, "matmap.service.probe")
    finally:
        path.unlink()
    assert {(i.module, i.string, i.guarded) for i in found} >= {
        ("matmap.export.cli", True, False), ("matmap.devkit.demo", True, False), ("cv2", False, True)}


def test_no_import_circle_among_project_modules(graph):
    cycles = [_cycle_path(c, graph) for c in _cycles(graph) if not all(_within(m, ("matmap.mapper",)) for m in c)]
    assert not cycles, "import circles: " + " | ".join(cycles)


def test_no_import_circle_in_the_mapper(graph):
    cycles = [_cycle_path(c, graph) for c in _cycles(graph) if all(_within(m, ("matmap.mapper",)) for m in c)]
    assert not cycles, "import circle in the mapper: " + " | ".join(cycles)


def test_runtime_imports_no_tool_no_export_no_torch(graph):
    offenders = []
    for module, targets in graph.items():
        if not _within(module, RUNTIME):
            continue
        for target, imports in targets.items():
            if not _within(target, FORBIDDEN_FOR_RUNTIME):
                continue
            for imp in imports:
                if imp.guarded and module in GUARDED_IMPORTS_ALLOWED and not imp.string:
                    continue
                kind = "string import" if imp.string else "guarded import" if imp.guarded else "import"
                offenders.append(f"{module} line {imp.line}: {kind} of {imp.module}")
    assert not offenders, "run time must not import tools, matmap.export or torch: " + "; ".join(offenders)


def test_runtime_has_no_dynamic_imports(graph):
    dynamic = [f"{m} line {i.line}" for m, t in graph.items() if _within(m, RUNTIME)
               for i in t.get("<dynamic>", [])]
    assert not dynamic, "imports the check cannot follow (non-literal import_module/__import__): " + "; ".join(dynamic)


def test_the_client_imports_nothing_of_the_server(graph):
    offenders = []
    for module, targets in graph.items():
        if not _within(module, CLIENT_SIDE):
            continue
        for target, imports in targets.items():
            top = target.split(".")[0]
            if top == "matmap":
                if not _within(target, CLIENT_SIDE) and target != "matmap":
                    offenders.append(f"{module} imports {target}")
            elif top in CLIENT_OPTIONAL:
                offenders += [f"{module} line {i.line}: {target} unguarded" for i in imports if not i.guarded]
            elif top not in CLIENT_THIRD_PARTY and not _is_stdlib(top):
                offenders.append(f"{module} imports {target} (not a matmap-client dependency)")
    assert not offenders, "; ".join(offenders)


def _is_stdlib(name: str) -> bool:
    import sys
    return name in sys.stdlib_module_names or name == "__future__"


def test_no_bare_folder_imports_anywhere():
    offenders = []
    paths = [p for root in [*PACKAGE_ROOTS, REPO_ROOT / "tests", REPO_ROOT / "deploy"] for p in root.rglob("*.py")
             if "__pycache__" not in p.parts and "node_modules" not in p.parts]
    for path in paths:
        for imp in imports_of(path, "matmap.probe"):
            if imp.module.split(".")[0] in BARE_NAMES:
                offenders.append(f"{path.relative_to(REPO_ROOT)} line {imp.line}: {imp.module}")
    assert not offenders, "use the matmap.* names: " + "; ".join(offenders)
