"""The house rules of the layout: which package may import which, and no import cycles.

Every import of the repository's packages is read from the source (top-level ones, those
inside functions and those under ``TYPE_CHECKING``: a dependency is a dependency wherever
it is written) and checked against two tables: the packages (DESIGN.md: ``groundstation``
and ``sim_bridge`` → ``firmware_ref`` → ``protocol``) and the subpackages of ``sim_bridge``
(``sim_bridge.DEPENDS_ON``, whose docstring explains it). Then the module graph must have
no cycle, in any package.
"""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

import sim_bridge

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "firmware_ref", "sim_bridge", "groundstation")

#: What each top-level package may import of the others (DESIGN.md, "Packages").
PACKAGE_DEPENDS_ON: dict[str, frozenset[str]] = {
    "protocol": frozenset(),
    "firmware_ref": frozenset({"protocol"}),
    "sim_bridge": frozenset({"firmware_ref", "protocol"}),
    "groundstation": frozenset({"firmware_ref", "protocol"}),
}


@dataclass(frozen=True)
class Edge:
    source: str  # importing module
    target: str  # imported module (a module of ours, or a package's __init__)
    where: str  # path:line


def module_names(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Every module of ``packages`` under ``root``, by dotted name (a package by its name)."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports(root: Path, packages: tuple[str, ...]) -> list[Edge]:
    """The import edges between the modules of ``packages``."""
    modules = module_names(root, packages)
    edges = []
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            where = f"{path.relative_to(root)}:{getattr(node, 'lineno', 0)}"
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_package else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join([*anchor, *([base] if base else [])])
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in modules else base)
            for target in targets:
                # "import a.b.c" depends on a.b.c; a name inside a module depends on it
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges.append(Edge(name, target, where))
    return edges


def _subpackage(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "sim_bridge" and len(parts) > 1 else None


def upward_imports(
    edges: list[Edge],
    package_rules: dict[str, frozenset[str]],
    sub_rules: dict[str, frozenset[str]],
) -> list[str]:
    """The edges the two tables do not allow, each as one readable line."""
    bad = []
    for e in edges:
        src_pkg, dst_pkg = e.source.split(".")[0], e.target.split(".")[0]
        if src_pkg != dst_pkg:
            if dst_pkg not in package_rules.get(src_pkg, frozenset()):
                bad.append(f"{e.where}: {e.source} imports {e.target} ({src_pkg} → {dst_pkg})")
            continue
        if src_pkg != "sim_bridge":
            continue
        src, dst = _subpackage(e.source), _subpackage(e.target)
        if src == dst:
            continue
        if src is None or dst is None:  # the package's own __init__ imports nothing
            bad.append(f"{e.where}: {e.source} imports {e.target}")
        elif dst not in sub_rules.get(src, frozenset()):
            bad.append(f"{e.where}: {e.source} imports {e.target} (sim_bridge.{src} → {dst})")
    return bad


def cycles(edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.source, set()).add(e.target)
        graph.setdefault(e.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


# -- the repository -----------------------------------------------------------------------------


def test_every_import_points_down():
    edges = imports(ROOT, PACKAGES)
    assert len(edges) > 300  # the reader found the imports (a parser that saw none passes)
    assert upward_imports(edges, PACKAGE_DEPENDS_ON, sim_bridge.DEPENDS_ON) == []


def test_no_module_imports_itself_back():
    assert cycles(imports(ROOT, PACKAGES)) == []


def test_the_rules_name_every_subpackage_and_point_one_way():
    on_disk = {p.name for p in (ROOT / "sim_bridge").iterdir() if (p / "__init__.py").exists()}
    assert on_disk | {"cli"} == set(sim_bridge.DEPENDS_ON)
    rules = sim_bridge.DEPENDS_ON
    for a, allowed in rules.items():
        assert allowed <= set(rules), a
        for b in allowed:
            assert a not in rules[b], f"{a} and {b} may import each other"


def test_each_subpackage_says_what_it_is():
    for init in sorted((ROOT / "sim_bridge").glob("*/__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8")))
        assert doc and len(doc) > 80, init


# -- the checker itself, on packages made for it ------------------------------------------------


def _tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_the_checker_finds_an_upward_import_and_a_cycle(tmp_path):
    _tree(tmp_path, {
        "protocol/__init__.py": "",
        "protocol/codec.py": "from firmware_ref import tick\n",  # upward
        "firmware_ref/__init__.py": "",
        "firmware_ref/tick.py": "import protocol.codec\n",
        "sim_bridge/__init__.py": "",
        "sim_bridge/world/__init__.py": "",
        "sim_bridge/world/plant.py": "def f():\n    from sim_bridge.runs.sil import run\n",
        "sim_bridge/runs/__init__.py": "",
        "sim_bridge/runs/sil.py": "from ..world.plant import f\nrun = f\n",
        "groundstation/__init__.py": "",
        "groundstation/cli.py": "from groundstation import console\n",
        "groundstation/console.py": "def g():\n    from groundstation.cli import main\n",
    })  # fmt: skip
    edges = imports(tmp_path, PACKAGES)
    rules = {"world": frozenset(), "runs": frozenset({"world"})}
    bad = upward_imports(edges, PACKAGE_DEPENDS_ON, rules)
    assert len(bad) == 2
    assert "protocol.codec imports firmware_ref.tick (protocol → firmware_ref)" in bad[0]
    assert "sim_bridge.world.plant imports sim_bridge.runs.sil (sim_bridge.world → runs)" in bad[1]
    assert cycles(edges) == [
        ["firmware_ref.tick", "protocol.codec"],
        ["groundstation.cli", "groundstation.console"],
        ["sim_bridge.runs.sil", "sim_bridge.world.plant"],
    ]


def test_the_checker_resolves_relative_and_package_imports(tmp_path):
    _tree(tmp_path, {
        "sim_bridge/__init__.py": "",
        "sim_bridge/links/__init__.py": "from .spec import parse\n",
        "sim_bridge/links/spec.py": "from . import base\n",
        "sim_bridge/links/base.py": "",
        "sim_bridge/fc/__init__.py": "",
        "sim_bridge/fc/f411.py": (
            "from sim_bridge.links import parse\nimport sim_bridge.links.base\n"
        ),
    })  # fmt: skip
    got = {(e.source, e.target) for e in imports(tmp_path, ("sim_bridge",))}
    assert got == {
        ("sim_bridge.links", "sim_bridge.links.spec"),
        ("sim_bridge.links.spec", "sim_bridge.links.base"),
        ("sim_bridge.fc.f411", "sim_bridge.links"),
        ("sim_bridge.fc.f411", "sim_bridge.links.base"),
    }
