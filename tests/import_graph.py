"""The import graph of ``kkl_casadi/`` and ``linear_check/``, its cycles and its layer order.

Run ``python tests/import_graph.py``: it prints the imports between folders, every cycle
(between files and between folders), every import from a lower layer to a higher one, and
every import of ``kkl_casadi`` by ``linear_check``; it exits 1 if there is any of these.
``tests/test_layers.py`` asserts the same.

What counts as an import: every ``import`` and ``from ... import`` statement anywhere in a file
(module level, inside functions, under ``if TYPE_CHECKING:`` — all of them), relative ones
resolved.  An import names one module, the most specific one its dotted name reaches: in
``from .x import y`` that is ``x.y`` when ``y`` is a submodule, else ``x``.  The parent packages
that Python runs first are not counted as edges (they would tie every module to the lazy
top-level ``kkl_casadi/__init__.py``); the import of a package itself (``from ..riccati import
X``) is an edge to that package's ``__init__``.

Folders: each subpackage of ``kkl_casadi`` (``kkl_casadi.riccati``, ...) is one node, each
top-level module of ``kkl_casadi`` (``kkl_casadi.errors``, ``kkl_casadi.storage``, ...) and
its ``__init__`` (``kkl_casadi``) their own; ``linear_check`` is one node.

The layers are those of the target layout of issue 38 (bottom to top); a module may import
only from its own layer or lower ones.  A module that no entry of :data:`LAYERS` covers is
reported too, so that a new module has to be placed.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("kkl_casadi", "linear_check")

#: module prefix -> layer (0 = bottom).  A module takes the layer of its longest prefix here;
#: names in :data:`EXACT` cover only themselves (``kkl_casadi`` is its ``__init__``, not the
#: whole package).
LAYERS = {
    # 0: the stand-alone checker, the version and the error classes
    "linear_check": 0,
    "kkl_casadi._version": 0,
    "kkl_casadi.errors": 0,
    # not in the plan's table: the one DeprecationWarning helper, used from several layers
    "kkl_casadi._deprecation": 0,
    # 1: base modules
    "kkl_casadi.integrate": 1,
    "kkl_casadi.least_squares": 1,
    "kkl_casadi.seeding": 1,
    "kkl_casadi.datasets": 1,
    "kkl_casadi.device": 1,
    "kkl_casadi.weights": 1,
    "kkl_casadi.storage": 1,
    "kkl_casadi.sampling": 1,
    "kkl_casadi.observer": 1,
    # 2: option tables of both stages, the variant table, their resolution
    "kkl_casadi.options": 2,
    # 3: CasADi -> torch
    "kkl_casadi.casadi_to_torch": 3,
    # 4: SymbolicSystem and the catalogue
    "kkl_casadi.systems": 4,
    # 5: simulator, inputs, baselines, metrics, figures, report (stage 2 uses the simulator)
    "kkl_casadi.evaluation": 5,
    # 6: stage 1
    "kkl_casadi.riccati": 6,
    # 7: stage 2
    "kkl_casadi.kkl": 7,
    # 8: torch -> CasADi -> C
    "kkl_casadi.torch_to_casadi": 8,
    # 9: pipeline, sweep, parallel, cli, export_run
    "kkl_casadi.job": 9,
    # 10: the lazy top-level package, the entry point and the deprecation shims
    "kkl_casadi": 10,
    "kkl_casadi.__main__": 10,
    "kkl_casadi.export": 10,
    "kkl_casadi.deploy": 10,
}
EXACT = frozenset({"kkl_casadi"})

#: (importer prefix, imported prefix) pairs that are refused whatever the layers say
FORBIDDEN = (("linear_check", "kkl_casadi"),)


@dataclass(frozen=True)
class Import:
    src: str      # importing module
    dst: str      # imported module (inside the packages)
    path: str     # file of src, relative to the root
    line: int

    def __str__(self):
        return f"{self.path}:{self.line}: {self.src} -> {self.dst}"


@dataclass
class Graph:
    root: Path
    split: tuple = (PACKAGES[0],)                 # packages whose children are folder nodes
    modules: dict = field(default_factory=dict)   # module name -> file path
    imports: list = field(default_factory=list)   # Import

    def edges(self):
        """module -> set of modules it imports (self-imports dropped)."""
        out = {m: set() for m in self.modules}
        for imp in self.imports:
            if imp.src != imp.dst:
                out[imp.src].add(imp.dst)
        return out


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(name: str, modules) -> str | None:
    """The longest prefix of the dotted ``name`` that is a module of the graph."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def build_graph(root: Path = ROOT, packages=PACKAGES, split=None) -> Graph:
    """Parse every ``.py`` file of ``packages`` under ``root`` and collect its imports.

    ``split``: the packages whose subpackages and top-level modules are separate folder
    nodes (default: the first of ``packages``); any other package is one node.
    """
    root = Path(root)
    g = Graph(root, tuple(packages[:1] if split is None else split))
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            g.modules[_module_name(path, root)] = path
    for mod, path in g.modules.items():
        is_pkg = path.name == "__init__.py"
        here = mod.split(".") if is_pkg else mod.split(".")[:-1]   # the module's package
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        rel = str(path.relative_to(root))
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    keep = len(here) - (node.level - 1)
                    if keep <= 0:
                        continue  # beyond the top package: not ours
                    base = ".".join(here[:keep] + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                # ``from base import y``: the submodule base.y if there is one, else base
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in g.modules else base
                           for a in node.names]
            for t in targets:
                dst = _resolve(t, g.modules)
                if dst is not None:
                    g.imports.append(Import(mod, dst, rel, node.lineno))
    g.imports = sorted(set(g.imports), key=lambda i: (i.path, i.line, i.dst))
    return g


def folder_of(module: str, split=(PACKAGES[0],)) -> str:
    """Subpackage or top-level module of a package in ``split`` (``a.b.c`` -> ``a.b``; the
    package's ``__init__`` is ``a``); a package not in ``split`` is one node."""
    parts = module.split(".")
    if parts[0] not in split:
        return parts[0]
    return ".".join(parts[:2])


def strongly_connected(edges: dict) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one node, sorted."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(edges) + 100))
    try:
        for v in sorted(edges):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return sorted(out)


def file_cycles(g: Graph) -> list[list[str]]:
    """Groups of modules that import each other, directly or through others."""
    return strongly_connected(g.edges())


def folder_imports(g: Graph) -> dict:
    """(folder, folder) -> the imports between two different folders."""
    out = {}
    for imp in g.imports:
        a, b = folder_of(imp.src, g.split), folder_of(imp.dst, g.split)
        if a != b:
            out.setdefault((a, b), []).append(imp)
    return dict(sorted(out.items()))


def folder_cycles(g: Graph) -> list[list[str]]:
    edges = {}
    for a, b in folder_imports(g):
        edges.setdefault(a, set()).add(b)
        edges.setdefault(b, set())
    return strongly_connected(edges)


def layer_of(module: str, layers=LAYERS, exact=EXACT):
    """The layer of ``module`` (its longest prefix in ``layers``), or None."""
    parts = module.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in layers and (cand not in exact or cand == module):
            return layers[cand]
        parts.pop()
    return None


def unlayered(g: Graph, layers=LAYERS, exact=EXACT) -> list[str]:
    return sorted(m for m in g.modules if layer_of(m, layers, exact) is None)


def upward_imports(g: Graph, layers=LAYERS, exact=EXACT) -> list[Import]:
    """Imports whose target sits on a higher layer than the importer."""
    out = []
    for imp in g.imports:
        a, b = layer_of(imp.src, layers, exact), layer_of(imp.dst, layers, exact)
        if a is not None and b is not None and b > a:
            out.append(imp)
    return out


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def forbidden_imports(g: Graph, forbidden=FORBIDDEN) -> list[Import]:
    return [imp for imp in g.imports
            if any(_under(imp.src, a) and _under(imp.dst, b) for a, b in forbidden)]


def problems(g: Graph, layers=LAYERS, exact=EXACT, forbidden=FORBIDDEN) -> list[str]:
    """Every finding as one line; empty when the graph is clean."""
    out = [f"file cycle: {' <-> '.join(c)}" for c in file_cycles(g)]
    out += [f"folder cycle: {' <-> '.join(c)}" for c in folder_cycles(g)]
    for imp in upward_imports(g, layers, exact):
        out.append(f"upward import (layer {layer_of(imp.src, layers, exact)} -> "
                   f"{layer_of(imp.dst, layers, exact)}): {imp}")
    out += [f"forbidden import: {imp}" for imp in forbidden_imports(g, forbidden)]
    out += [f"module without a layer: {m}" for m in unlayered(g, layers, exact)]
    return out


def main() -> int:
    g = build_graph()
    print(f"{len(g.modules)} modules, {len(g.imports)} imports")
    print("\nimports between folders (count):")
    for (a, b), imps in folder_imports(g).items():
        la, lb = layer_of(a), layer_of(b)
        mark = "  UPWARD" if la is not None and lb is not None and lb > la else ""
        print(f"  {a} [{la}] -> {b} [{lb}]: {len(imps)}{mark}")
    found = problems(g)
    cycles = file_cycles(g)
    if cycles:
        print("\nfile cycles:")
        for c in cycles:
            print("  " + " <-> ".join(c))
            members = set(c)
            for imp in g.imports:
                if imp.src in members and imp.dst in members and imp.src != imp.dst:
                    print(f"    {imp}")
    for title, kind in (("folder cycles", "folder cycle: "),
                        ("upward imports", "upward import"),
                        ("forbidden imports", "forbidden import: "),
                        ("modules without a layer", "module without a layer: ")):
        lines = [p for p in found if p.startswith(kind)]
        if lines:
            print(f"\n{title}:")
            for line in lines:
                print("  " + line)
    print(f"\n{len(found)} problem(s)" if found else "\nno cycle, no upward import")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
