"""The layering of src/allsource, read from the source with `ast`.

Every package or top-level module has a rank; it may import only from lower
ranks, or from its own rank where that makes no circle. Imports inside
functions count, relative ones too; imports under `if TYPE_CHECKING:` do not
(they never run). A few pairs are ruled out beyond the ranks (RULES), and the
installed package never reaches into the checkout's benchmarks/.
"""

from __future__ import annotations

import ast
import functools
from dataclasses import dataclass
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "allsource"

# lower may not import higher; a new package or module gets its place here
RANKS = {
    "allsource": 0,        # the package's __init__.py
    "measurement": 0, "noise": 0, "progress": 0, "geodesy": 0, "trajectory_io": 0,
    "factors": 1,
    "api": 2,              # the types plugins see
    "rig": 3, "sim_api": 3,    # sim_api: the types a sensor's simulator model sees
    "registry": 3,         # finds the sensor types through entry points; imports none of them
    "motion": 4, "vision": 4,
    "core": 5, "sensors": 5,
    "estimator": 6,        # the composition root: the default registry into core.Estimator
    "sim": 6, "gnss": 6, "datasets": 6, "ros": 6, "evaluation": 6, "selection": 6, "sanity": 6,
    "rig_template": 6,
    "runner": 7, "live": 7, "viz": 7, "batch": 7,   # batch: many runs, through the runner
    "runner": 7, "live": 7, "viz": 7,
    "quickstart_log": 7,   # the quickstart's stand-in logger (allsource example quickstart writes it out)
    "cli": 8,
    "node": 8,             # the ROS node: over live, beside the CLI (which imports it in its command)
}

# pairs ruled out whatever the ranks say
RULES = {
    ("core", "sensors"): "the core never names a concrete sensor: the registry is passed in",
    ("sensors", "core"): "a sensor plugin sees api and motion/, never the core",
    ("evaluation", "selection"): "evaluation is below the selection: the selection hands it plain data",
    ("sim", "sensors"): "the simulator imports no plugin module (a sensor's simulator model sees sim_api)",
    ("gnss", "sensors"): "GNSS processing imports no plugin module (geodesy.py holds the frames)",
    ("datasets", "sensors"): "a dataset converter imports no plugin module (it writes measurements)",
}


@dataclass(frozen=True)
class Edge:
    file: str        # under the package root, e.g. "core/estimator.py"
    line: int
    src: str         # the importing package or module
    target: str      # the module named, e.g. "allsource.registry" or "benchmarks.bench"
    dst: str | None  # the imported package or module; None outside the package

    def __str__(self):
        return f"src/allsource/{self.file}:{self.line}: {self.src} imports {self.target}"


def unit_of(rel: Path) -> str:
    """The package or top-level module a file belongs to."""
    if len(rel.parts) == 1:
        return "allsource" if rel.name == "__init__.py" else rel.stem
    return rel.parts[0]


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the nodes under `if TYPE_CHECKING:` / `if typing.TYPE_CHECKING:`."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            for stmt in node.body:
                out.update(id(n) for n in ast.walk(stmt))
    return out


def edges_of(root: Path, path: Path) -> list[Edge]:
    rel = path.relative_to(root)
    src = unit_of(rel)
    package = ["allsource", *rel.parts[:-1]]     # the package a relative import starts from
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    skip = _type_checking_only(tree)
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module
            # `from allsource import x` / `from . import x`: x may be a module of its own
            named = base == "allsource" or not node.module
            targets = [f"{base}.{a.name}" for a in node.names] if named else [base]
        else:
            continue
        for t in targets:
            parts = t.split(".")
            if parts[0] == "allsource":
                dst = parts[1] if len(parts) > 1 and _is_unit(root, parts[1]) else "allsource"
            elif parts[0] == "benchmarks":
                dst = None
            else:
                continue
            if dst != src:
                out.append(Edge(rel.as_posix(), node.lineno, src, t, dst))
    return out


def _is_unit(root: Path, name: str) -> bool:
    return (root / f"{name}.py").is_file() or (root / name / "__init__.py").is_file() or name in RANKS


@functools.cache
def all_edges(root: Path = SRC) -> list[Edge]:
    return [e for f in sorted(root.rglob("*.py")) for e in edges_of(root, f)]


def units(root: Path = SRC) -> dict[str, str]:
    """Each package or module of the tree -> one of its files (for the message)."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        out.setdefault(unit_of(f.relative_to(root)), f.relative_to(root).as_posix())
    return out


def checked(edges: list[Edge]) -> list[Edge]:
    """The edges inside the package that the checks apply to."""
    return [e for e in edges if e.dst is not None]


def upward(edges: list[Edge]) -> list[str]:
    return [f"{e}: {e.src} (rank {RANKS[e.src]}) may not import {e.dst} (rank {RANKS[e.dst]})"
            for e in edges if e.src in RANKS and e.dst in RANKS and RANKS[e.dst] > RANKS[e.src]]


def circles(edges: list[Edge]) -> list[str]:
    """Each import circle between packages (a strongly connected set), with its edges."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.src, set()).add(e.dst)
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):   # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(comp) > 1:
                found.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [f"import circle {' <-> '.join(sorted(c))}:\n    "
            + "\n    ".join(str(e) for e in edges if e.src in c and e.dst in c) for c in found]


def ruled_out(edges: list[Edge]) -> list[str]:
    return [f"{e}: {RULES[e.src, e.dst]}" for e in edges if (e.src, e.dst) in RULES]


# ------------------------------------------------------------------ the package
def test_every_package_and_module_has_a_rank():
    missing = [f"{u} (src/allsource/{f})" for u, f in units().items() if u not in RANKS]
    missing += [f"{e.dst} ({e})" for e in all_edges() if e.dst is not None and e.dst not in RANKS]
    assert not missing, "place these in RANKS (tests/test_layering.py): " + ", ".join(missing)


def test_no_upward_import():
    bad = upward(checked(all_edges()))
    assert not bad, "imports from a higher rank:\n" + "\n".join(bad)


def test_no_import_circle():
    bad = circles(checked(all_edges()))
    assert not bad, "\n".join(bad)


def test_the_pairs_ruled_out():
    bad = ruled_out(checked(all_edges()))
    assert not bad, "\n".join(bad)


# the one sys.path edit allowed, with its reason: a system folder, never the checkout
SYS_PATH_EDITS = {
    ("node/ros1.py", "sys.path.append(str(DEBIAN_ROS))"):
        "Debian's rospy installs for the system Python only: appended last when rospy is not importable",
}


def test_the_installed_package_does_not_reach_into_the_checkout():
    """benchmarks/ is not installed: no module imports it or edits sys.path to find it."""
    bad = [f"{e}: benchmarks/ is not installed" for e in all_edges() if e.dst is None]
    for f in sorted(SRC.rglob("*.py")):
        tree = ast.parse(f.read_text(encoding="utf-8"))
        rel = f.relative_to(SRC).as_posix()
        allowed = {id(n) for call in ast.walk(tree) if isinstance(call, ast.Call)
                   and (rel, ast.unparse(call)) in SYS_PATH_EDITS for n in ast.walk(call)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and ast.unparse(node) == "sys.path" and id(node) not in allowed:
                bad.append(f"src/allsource/{f.relative_to(SRC).as_posix()}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, "\n".join(bad)


# ------------------------------------------------------------------ the checker itself
@pytest.fixture
def tree(tmp_path):
    """A small package: rig imports sensors upward inside a function, core and
    sensors import each other (relative, and absolute), api's import of rig is
    for type checking only."""
    root = tmp_path / "allsource"
    files = {
        "__init__.py": "",
        "api.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .rig import Rig\n",
        "rig.py": "def f():\n    from .sensors.gps import GpsSensor\n",
        "core/__init__.py": "",
        "core/estimator.py": "from ..sensors import imu\nfrom .. import api\n",
        "sensors/__init__.py": "",
        "sensors/imu.py": "import allsource.core.estimator\n",
        "cli.py": "from benchmarks.bench import run_bench\n",
    }
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def test_the_checker_finds_upward_imports_circles_and_rules(tree):
    edges = all_edges(tree)
    assert {(e.file, e.line, e.dst) for e in edges} == {
        ("rig.py", 2, "sensors"), ("core/estimator.py", 1, "sensors"), ("core/estimator.py", 2, "api"),
        ("sensors/imu.py", 1, "core"), ("cli.py", 1, None)}
    inside = checked(edges)
    assert upward(inside) == [
        "src/allsource/rig.py:2: rig imports allsource.sensors.gps: rig (rank 3) may not import "
        "sensors (rank 5)"]
    circle, = circles(inside)
    assert circle.startswith("import circle core <-> sensors:") and "sensors/imu.py:1" in circle
    assert len(ruled_out(inside)) == 2
