"""The layer order of ulscal (docs/architecture.md), checked on the import graph.

Every module of ``ulscal/`` is parsed with `ast` (module-level *and* function-level imports,
relative imports resolved, ``importlib.import_module("ulscal…")`` with a literal name counted
too); a package is ``ulscal.<name>`` (``ulscal/errors.py``, ``ulscal/cores.py`` and the root
``ulscal/__init__.py`` count as units of their own). The tests fail on

1. an import cycle between packages;
2. an import that runs up the layer order, or across one level (packages on one level do not
   import each other);
3. a module outside ``ulscal/cli`` importing ``ulscal.cli``;
4. a notebook (``notebooks/*.ipynb``) importing ``ulscal.cli``.

A package that is in no level fails too: a new package takes its place in `LAYERS` and in
docs/architecture.md.
"""

from __future__ import annotations

import ast
import json
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "ulscal"

#: Bottom to top; a package imports only packages on lower levels (docs/architecture.md).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("ulscal", "ulscal.errors"),                                   # the version, the typed-error base
    ("ulscal.geometry", "ulscal.cores"),                           # transforms, rays, fits, ray caster; core count
    ("ulscal.optics", "ulscal.io", "ulscal.jigs", "ulscal.protocol"),
    ("ulscal.camera", "ulscal.laser"),
    ("ulscal.scanner",),
    ("ulscal.calib",),
    ("ulscal.capture",),
    ("ulscal.msis",),
    ("ulscal.sim", "ulscal.metrology"),
    ("ulscal.cli",),
)
LEVEL = {pkg: k for k, level in enumerate(LAYERS) for pkg in level}

#: Narrower rules inside the order: (importer, imported package) → the only modules it may use.
#: The sonar's capture files are records in the laser scanner's container format.
ONLY = {("ulscal.msis", "ulscal.capture"): {"ulscal.capture", "ulscal.capture.rawfile", "ulscal.capture.errors"}}


# ----------------------------------------------------------------------------- the graph
def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(name: str) -> bool:
    p = ROOT.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def imports_of(tree: ast.AST, module: str, is_package: bool) -> list[tuple[str, int]]:
    """``(imported ulscal module, line)`` for every import in ``tree`` (any depth)."""
    here = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            for a in node.names:                     # `from ulscal import cli` imports ulscal.cli
                sub = f"{name}.{a.name}"
                found.append((sub if a.name != "*" and _is_module(sub) else name, node.lineno))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append((node.args[0].value, node.lineno))
    return [(n, line) for n, line in found if n == "ulscal" or n.startswith("ulscal.")]


#: Modules that count as part of another unit: ``ulscal/__main__.py`` (``python -m ulscal``) is an
#: entry point of the command line, like the ``ulscal`` console script, so it is ``ulscal.cli``.
UNIT_OF = {"ulscal.__main__": "ulscal.cli"}


def package_of(name: str) -> str:
    if name in UNIT_OF:
        return UNIT_OF[name]
    parts = name.split(".")
    return ".".join(parts[:2])


def build_graph() -> dict[str, list[tuple[str, int]]]:
    """Module → its ulscal imports ``(module, line)``, for every ``ulscal/**/*.py``."""
    graph = {}
    for path in sorted(PKG.rglob("*.py")):
        mod = _module_name(path)
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        graph[mod] = imports_of(tree, mod, path.name == "__init__.py")
    return graph


@pytest.fixture(scope="module")
def graph():
    return build_graph()


def _edges(graph):
    """Package edges ``(from package, to package) → [(module, imported, line)]`` (no self-edges)."""
    edges = defaultdict(list)
    for mod, imps in graph.items():
        for name, line in imps:
            a, b = package_of(mod), package_of(name)
            if a != b:
                edges[(a, b)].append((mod, name, line))
    return edges


# ----------------------------------------------------------------------------- the tests
def test_the_graph_sees_the_imports(graph):
    """The parser is not blind: known edges at module and function level are found."""
    assert len(graph) > 100
    assert any(n == "ulscal.geometry.transforms" for n, _ in graph["ulscal.sim.scene"])       # module level
    assert any(n == "ulscal.geometry.raycast" for n, _ in graph["ulscal.metrology.registration"])  # in a function
    assert any(n == "ulscal.cli.convert_cmd" for n, _ in graph["ulscal.cli.main"])
    tree = ast.parse("def f():\n    from . import b\n    from .c import d\n    import ulscal.x\n")
    assert [n for n, _ in imports_of(tree, "ulscal.pkg.a", False)] == ["ulscal.pkg", "ulscal.pkg.c", "ulscal.x"]


def test_every_package_has_a_level():
    pkgs = {"ulscal"} | {package_of(_module_name(p)) for p in PKG.rglob("*.py")}
    missing = sorted(pkgs - set(LEVEL))
    assert not missing, (f"packages in no level of the layer order: {missing}; give each its level in "
                         "tests/test_architecture.py LAYERS and in docs/architecture.md")
    doc = (ROOT / "docs" / "architecture.md").read_text()
    undocumented = sorted(p for p in LEVEL if p != "ulscal" and f"`{p}`" not in doc)
    assert not undocumented, f"docs/architecture.md does not name {undocumented}"


def test_no_import_cycle_between_packages(graph):
    edges = _edges(graph)
    succ = defaultdict(set)
    for a, b in edges:
        succ[a].add(b)
    # Tarjan's strongly connected components
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            sccs.append(comp)

    for v in sorted(set(succ) | {b for s in succ.values() for b in s}):
        if v not in index:
            visit(v)
    cycles = [sorted(c) for c in sccs if len(c) > 1]
    detail = [f"{a} → {b}: {m} imports {n} (line {line})" for c in cycles for (a, b), uses in sorted(edges.items())
              if a in c and b in c for m, n, line in uses[:3]]
    assert not cycles, f"import cycles between packages {cycles}:\n" + "\n".join(detail)


def test_no_import_runs_up_the_layer_order(graph):
    bad = []
    for (a, b), uses in sorted(_edges(graph).items()):
        if a not in LEVEL or b not in LEVEL:
            continue                                   # test_every_package_has_a_level says so
        for mod, name, line in uses:
            if LEVEL[b] >= LEVEL[a]:
                bad.append(f"{mod} (level {LEVEL[a]}) imports {name} (level {LEVEL[b]}), line {line}")
            elif (a, b) in ONLY and name not in ONLY[(a, b)]:
                bad.append(f"{mod} imports {name}, line {line}: {a} may use only {sorted(ONLY[(a, b)])} of {b}")
    assert not bad, "imports against the layer order (docs/architecture.md):\n" + "\n".join(bad)


def test_only_the_cli_imports_the_cli(graph):
    bad = [f"{mod} imports {name} (line {line})" for mod, imps in graph.items() if package_of(mod) != "ulscal.cli"
           for name, line in imps if package_of(name) == "ulscal.cli"]
    assert not bad, ("ulscal.cli only parses arguments and prints; move what these use into the library:\n"
                     + "\n".join(bad))


NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _notebook_code(path: Path) -> str:
    nb = json.loads(path.read_text(encoding="utf-8"))
    lines = []
    for cell in nb.get("cells", []):
        if cell.get("cell_type") == "code":
            src = cell.get("source", "")
            src = "".join(src) if isinstance(src, list) else src
            lines += [ln for ln in src.splitlines() if not ln.lstrip().startswith(("%", "!"))]
    return "\n".join(lines)


def test_notebooks_do_not_import_the_cli():
    assert NOTEBOOKS, "no notebooks found"
    bad = []
    for path in NOTEBOOKS:
        tree = ast.parse(_notebook_code(path), filename=str(path))
        bad += [f"{path.name} imports {name} (code line {line})" for name, line in imports_of(tree, "__main__", False)
                if package_of(name) == "ulscal.cli"]
    assert not bad, "notebooks call the library, not ulscal.cli:\n" + "\n".join(bad)
