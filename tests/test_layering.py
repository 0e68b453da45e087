"""The import layering, checked statically (the modules are parsed, never imported).

The packages form layers, and imports only go down::

    pushpredict_core  <-  rig_sim  <-  pushpredict_data  <-  pushpredict_ros  <-  pushpredict (CLI)

- ``pushpredict_core`` imports only the standard library, numpy and scipy;
- nothing imports the CLI package ``pushpredict`` except itself (and tests, bench, scripts);
- ROS (rclpy, message packages) is used only by ``pushpredict_ros`` and the CLI;
- the simulators and OpenCV are never imported by the core or the data package;
- no circle of imports between modules.

Every import counts, including ones inside functions and under ``TYPE_CHECKING``:
a function-level import hides a dependency from the import machinery, not from
the reader.  docs/dev/architecture.md describes the layers.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Lower rank = lower layer; a module may import its own or a lower layer.
LAYERS: dict[str, int] = {
    "pushpredict_core": 0,
    "rig_sim": 1,
    "pushpredict_data": 2,
    "pushpredict_ros": 3,
    "pushpredict": 4,
}

#: Third-party distributions each package may import (beyond the standard library
#: and the project's own lower layers).  ``None`` = no restriction.
THIRD_PARTY: dict[str, frozenset[str] | None] = {
    "pushpredict_core": frozenset({"numpy", "scipy"}),
    "rig_sim": None,
    "pushpredict_data": None,
    "pushpredict_ros": None,
    "pushpredict": None,
}

#: Single modules allowed one more distribution: the core's compiled kernels use numba (the guide
#: names it for hot loops); nothing else in the core may import it.
MODULE_EXTRA: dict[str, frozenset[str]] = {
    "pushpredict_core.compiled": frozenset({"numba"}),
    "pushpredict_core.compiled_lwpr": frozenset({"numba"}),
}

#: Imports each package must never make, whatever the layers say.
FORBIDDEN: dict[str, frozenset[str]] = {
    "rig_sim": frozenset({"rclpy", "rosbags"}),
    "pushpredict_data": frozenset({"rclpy", "pybullet", "pybullet_utils", "mujoco", "cv2"}),
}

#: The project's interface package (generated messages), counted as ROS.
ROS_PACKAGES = frozenset({
    "rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "std_srvs", "geometry_msgs",
    "sensor_msgs", "nav_msgs", "visualization_msgs", "pushpredict_interfaces", "rosidl_runtime_py",
})
ROS_ALLOWED = frozenset({"pushpredict_ros", "pushpredict"})

#: Circles of imports that exist today inside files other work is changing; each
#: entry names its way out.  A circle not listed here fails the test.
KNOWN_CYCLES: frozenset[frozenset[str]] = frozenset({
})


@dataclass(frozen=True)
class Import:
    """One import statement's target, resolved to an absolute dotted name."""

    importer: str
    target: str
    line: int
    #: False for the ``a.b`` of ``from a import b`` (which may name a submodule
    #: or just an attribute): used for the module graph, not for the rules.
    stated: bool = True


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of a source file below ``root``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(module: str, source: str, *, is_package: bool = False) -> list[Import]:
    """All imports in ``source`` (any depth), as absolute names.

    ``from a import b`` yields ``a.b`` as well as ``a``, so an import of a
    submodule through its package counts as an edge to the submodule.
    """
    tree = ast.parse(source)
    package = module if is_package else module.rpartition(".")[0]
    found: list[Import] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend(Import(module, alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.append(Import(module, target, node.lineno))
            found.extend(Import(module, f"{target}.{alias.name}", node.lineno, stated=False)
                         for alias in node.names if alias.name != "*")
    return found


def collect(root: Path) -> tuple[dict[str, list[Import]], dict[str, Path]]:
    """Imports of every module in the layered packages, and where each module lives."""
    graph: dict[str, list[Import]] = {}
    files: dict[str, Path] = {}
    for package in LAYERS:
        for path in sorted((root / package).rglob("*.py")):
            name = module_name(path, root)
            files[name] = path
            graph[name] = imports_of(name, path.read_text(encoding="utf-8"),
                                     is_package=path.name == "__init__.py")
    return graph, files


def layer_of(name: str) -> str | None:
    top = name.split(".")[0]
    return top if top in LAYERS else None


def violations(graph: Mapping[str, Iterable[Import]]) -> list[str]:
    """Every import that breaks a rule, one line each (``module:line: what``)."""
    problems: list[str] = []
    for module, found in graph.items():
        home = layer_of(module)
        if home is None:
            continue
        for imp in found:
            if not imp.stated:
                continue
            top = imp.target.split(".")[0]
            where = f"{module}:{imp.line}: imports {imp.target}"
            target_layer = layer_of(imp.target)
            if target_layer is not None:
                if LAYERS[target_layer] > LAYERS[home]:
                    problems.append(f"{where} (upwards: {home} is below {target_layer})")
                continue
            if top in sys.stdlib_module_names or top == "__future__":
                continue
            if top in FORBIDDEN.get(home, frozenset()):
                problems.append(f"{where} ({home} must not use {top})")
            elif top in ROS_PACKAGES and home not in ROS_ALLOWED:
                problems.append(f"{where} (ROS is used only by {sorted(ROS_ALLOWED)})")
            elif (allowed := THIRD_PARTY[home]) is not None and top not in allowed | MODULE_EXTRA.get(module, set()):
                problems.append(f"{where} ({home} may import only the standard library and {sorted(allowed)})")
    return problems


def module_edges(graph: Mapping[str, Iterable[Import]]) -> dict[str, set[str]]:
    """Module -> project modules it imports (targets resolved to known modules)."""
    known = set(graph)
    edges: dict[str, set[str]] = {m: set() for m in graph}
    for module, found in graph.items():
        for imp in found:
            parts = imp.target.split(".")
            while parts and ".".join(parts) not in known:
                parts.pop()
            if parts:
                target = ".".join(parts)
                # "from pkg import name" also yields "pkg"; a package's own
                # __init__ importing its submodules is not a circle with them.
                if target != module and not module.startswith(target + "."):
                    edges[module].add(target)
    return edges


def cycles(edges: Mapping[str, Iterable[str]]) -> list[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []
    counter = 0
    for start in sorted(edges):
        if start in index:
            continue
        work: list[tuple[str, Iterable[str]]] = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component: set[str] = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(frozenset(component))
    return found


def package_edges(edges: Mapping[str, Iterable[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {p: set() for p in LAYERS}
    for module, targets in edges.items():
        home = layer_of(module)
        for target in targets:
            other = layer_of(target)
            if home and other and other != home:
                out[home].add(other)
    return out


@pytest.fixture(scope="module")
def project() -> dict[str, list[Import]]:
    graph, _ = collect(ROOT)
    assert len(graph) > 50, "found too few modules; is ROOT right?"
    return graph


def test_imports_go_down_only(project: dict[str, list[Import]]) -> None:
    assert violations(project) == []


def test_no_package_imports_the_cli(project: dict[str, list[Import]]) -> None:
    importers = sorted({m for m, found in project.items() if layer_of(m) != "pushpredict"
                        for imp in found if layer_of(imp.target) == "pushpredict"})
    assert importers == []


def test_no_circle_between_packages(project: dict[str, list[Import]]) -> None:
    assert cycles(package_edges(module_edges(project))) == []


def test_no_circle_of_modules(project: dict[str, list[Import]]) -> None:
    found = cycles(module_edges(project))
    unknown = [sorted(c) for c in found if c not in KNOWN_CYCLES]
    assert unknown == []


# The checker itself: each rule fires on a synthetic module that breaks it.

@pytest.mark.parametrize(("module", "source", "match"), [
    ("pushpredict_core.bad", "import rclpy\n", "ROS is used only"),
    ("pushpredict_core.bad", "import yaml\n", "standard library and ['numpy', 'scipy']"),
    ("pushpredict_core.bad", "import numba\n", "standard library and"),  # numba: pushpredict_core.compiled only
    ("pushpredict_core.bad", "import pybullet\n", "standard library and"),
    ("pushpredict_core.bad", "def f():\n    from rig_sim import world\n", "upwards"),
    ("pushpredict_core.bad", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pushpredict_data\n",
     "upwards"),
    ("pushpredict_ros.bad", "from pushpredict.cli import main\n", "upwards: pushpredict_ros is below pushpredict"),
    ("pushpredict_data.bad", "from pushpredict_ros import common\n", "upwards"),
    ("pushpredict_data.bad", "import rclpy\n", "must not use rclpy"),
    ("rig_sim.bad", "from ..pushpredict_data import bags\n", "upwards"),
    ("rig_sim.bad", "from pushpredict_data.bags import write\n", "upwards"),
    ("rig_sim.bad", "from std_msgs.msg import Header\n", "ROS is used only"),
])
def test_checker_finds_a_bad_import(module: str, source: str, match: str) -> None:
    found = violations({module: imports_of(module, source)})
    assert len(found) == 1
    assert match in found[0]
    assert found[0].startswith(f"{module}:")


@pytest.mark.parametrize(("module", "source"), [
    ("pushpredict_core.good", "import math\nimport numpy as np\nfrom scipy.spatial import cKDTree\n"),
    ("pushpredict_core.good", "from . import transforms\nfrom .predictors import base\n"),
    ("pushpredict_ros.good", "import rclpy\nfrom pushpredict_data import bags\nfrom rig_sim import world\n"),
    ("pushpredict.good", "from pushpredict_ros import launcher\n"),
])
def test_checker_accepts_a_good_import(module: str, source: str) -> None:
    assert violations({module: imports_of(module, source)}) == []


def test_relative_imports_resolve() -> None:
    targets = {i.target for i in imports_of("pushpredict_core.predictors.kdef", "from ..kde import KDE\n")}
    assert "pushpredict_core.kde" in targets
    targets = {i.target for i in imports_of("pushpredict_core.predictors", "from . import base\n", is_package=True)}
    assert "pushpredict_core.predictors.base" in targets


def test_checker_finds_a_circle() -> None:
    graph = {
        "pushpredict_core.a": imports_of("pushpredict_core.a", "from . import b\n"),
        "pushpredict_core.b": imports_of("pushpredict_core.b", "def f():\n    from .c import g\n"),
        "pushpredict_core.c": imports_of("pushpredict_core.c", "import pushpredict_core.a\n"),
        "pushpredict_core.d": imports_of("pushpredict_core.d", "from . import a\n"),
    }
    assert cycles(module_edges(graph)) == [frozenset({"pushpredict_core.a", "pushpredict_core.b",
                                                      "pushpredict_core.c"})]


def test_package_importing_its_submodules_is_no_circle() -> None:
    graph = {
        "pushpredict_core.predictors": imports_of("pushpredict_core.predictors", "from .base import P\n",
                                                  is_package=True),
        "pushpredict_core.predictors.base": imports_of("pushpredict_core.predictors.base", "import numpy\n"),
    }
    assert cycles(module_edges(graph)) == []
