"""The package's import graph has no cycles, counting every import (inside functions too), and no dynamic imports.

An ``ast`` scan of every ``torchrl_cadm/**/*.py``: relative imports are resolved, and ``from pkg import submodule``
counts as importing the submodule. The strongly connected components are Tarjan's.
"""

import ast
import collections
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repo (tests/..)
PKG = "torchrl_cadm"


def modules() -> dict[str, str]:
    """``{module name: path}`` of every module of the package (a package under its own name)."""
    out = {}
    for dirpath, _, filenames in os.walk(os.path.join(ROOT, PKG)):
        for filename in filenames:
            if filename.endswith(".py"):
                path = os.path.join(dirpath, filename)
                name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return out


def edges(mods: dict[str, str]) -> list[tuple[str, str, int]]:
    """``(importer, imported, line)`` for every import of a package module, wherever it stands."""

    def resolve(name):
        parts = name.split(".")
        while parts and ".".join(parts) not in mods:
            parts.pop()
        return ".".join(parts) or None

    out = []
    for module, path in mods.items():
        with open(path) as f:
            tree = ast.parse(f.read())
        is_pkg = path.endswith("__init__.py")
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = module.split(".") if is_pkg else module.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                targets = [f"{source}.{alias.name}" if resolve(f"{source}.{alias.name}") == f"{source}.{alias.name}"
                           else source for alias in node.names]
            else:
                continue
            for target in targets:
                imported = resolve(target) if target.startswith(PKG) else None
                if imported and imported != module:
                    out.append((module, imported, node.lineno))
    return out


def cycles(es: list[tuple[str, str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    graph = collections.defaultdict(set)
    for src, dst, _ in es:
        graph[src].add(dst)
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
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
                found.append(sorted(component))

    for v in list(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles():
    es = edges(modules())
    found = cycles(es)
    assert found == [], [(src, dst, line) for src, dst, line in es if any({src, dst} <= set(c) for c in found)]


def test_the_scan_sees_imports_inside_functions():
    es = edges(modules())
    assert ("torchrl_cadm.planners.rollout", "torchrl_cadm.envs.task") in {(src, dst) for src, dst, _ in es}
    assert cycles([("a", "b", 1), ("b", "c", 2), ("c", "a", 3), ("c", "d", 4)]) == [["a", "b", "c"]]


def test_no_dynamic_imports_of_the_package():
    dynamic = re.compile(r"""import_module\(\s*f?["']torchrl_cadm""")
    for path in modules().values():
        with open(path) as f:
            assert not dynamic.search(f.read()), path


#: the layers of docs/design.md ("Which way the imports go"), lowest first; a module belongs to the layer of its
#: longest matching name prefix, and may import only modules of its own layer or below
LAYERS = (
    ("torchrl_cadm", "torchrl_cadm.metadata", "torchrl_cadm.precision", "torchrl_cadm.conf"),
    ("torchrl_cadm.envs",),
    ("torchrl_cadm.modules", "torchrl_cadm.objectives", "torchrl_cadm.planners", "torchrl_cadm.data"),
    ("torchrl_cadm.methods",),
    ("torchrl_cadm.training.fit",),
    ("torchrl_cadm.training.config",),
    ("torchrl_cadm.training",),
    ("torchrl_cadm.modelfree", "torchrl_cadm.analysis"),
    ("torchrl_cadm.training.overrides", "torchrl_cadm.training.recipe_help", "torchrl_cadm.training.cli"),
)


def layer(module: str) -> int:
    best, found = -1, None
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), i
    assert found is not None, f"{module} is in no layer of docs/design.md"
    return found


def test_no_module_imports_one_above_it():
    """The layering docs/design.md states holds for every import, inside functions too."""
    upward = [(src, dst, line) for src, dst, line in edges(modules()) if layer(dst) > layer(src)]
    assert upward == []
    assert layer("torchrl_cadm.training.harness") > layer("torchrl_cadm.training.config") > layer("torchrl_cadm.methods")
