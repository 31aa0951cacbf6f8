"""The import rules between the project's packages, read from the source (docs/architecture.md).

The graph is built from every ``import`` statement of every module, with
:mod:`ast`: imports inside functions (the lazy ones) count like the others, and
so do those under ``if TYPE_CHECKING``, because a rule that holds only at run
time is not one a reader can rely on. Each rule is a function of the graph, and
each has a test that plants a violation in a made-up tree and sees it reported,
so none of them can pass by finding nothing.

Rules so far:

* no import cycle anywhere (a cycle makes import order matter and hides which
  module builds on which);
* each product package imports only the project packages below it
  (:data:`MAY_IMPORT`): in particular none imports the lab;
* the fake drive, which runs beside the edge daemon, needs nothing beyond the
  standard library, whatever it imports on the way;
* every file ``docs/architecture.md`` names exists, and its concept map names
  the file of each concept of the paper, so the map cannot rot.

``common`` staying free of numpy at import time is checked by running it, in
``tests/test_common_light.py``.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Every package of the project, product and lab.
PACKAGES = ("common", "edge_daemon", "cloud_pool", "telemetry", "lab")
#: The product packages and the project packages each may import (itself included).
#: The lab may import anything; nothing of the product imports the lab.
MAY_IMPORT: Mapping[str, frozenset[str]] = {
    "common": frozenset({"common"}),
    "edge_daemon": frozenset({"edge_daemon", "common"}),
    "telemetry": frozenset({"telemetry", "common"}),
    "cloud_pool": frozenset({"cloud_pool", "common", "telemetry"}),
}
#: Modules that must run with the standard library alone (they run on the edge board).
STDLIB_ONLY = ("lab.fake_drive",)
#: The page with the import rule and the map from each concept to its file.
ARCHITECTURE = REPO / "docs" / "architecture.md"
#: Files the concept map must name: one per concept of the paper and the system.
CONCEPT_FILES = frozenset(
    {
        "cloud_pool/ddpc/window.py",  # Hankel window
        "cloud_pool/ddpc/predictor.py",  # eqs. 14-15
        "cloud_pool/ddpc/control.py",  # eq. 17
        "cloud_pool/ddpc/excitation.py",  # enough data?
        "cloud_pool/switching.py",  # the PID -> DDPC switch
        "common/compensator.py",  # the compensator
        "common/bind.py",  # the bind table
        "common/session.py",  # bind renewal at the edge
        "common/guard.py",  # the safety guard
        "common/protocol.py",  # the wire protocol
        "common/schema.py",  # the schema engine
        "common/errors.py",  # the local errors' base
        "telemetry/sink.py",  # telemetry
    }
)


@dataclass(frozen=True)
class Import:
    """One import statement's target, as written and where."""

    target: str
    line: int


@dataclass
class Graph:
    """Project modules, each with the project modules and the outside top-level names it imports."""

    inside: dict[str, dict[str, int]]
    outside: dict[str, dict[str, int]]


def module_files(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    """Dotted module name to file, for every ``.py`` file of ``packages`` under ``root``."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def imports_of(name: str, path: Path, is_package: bool) -> list[Import]:
    """Every module an import statement anywhere in the file names (relative ones resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [Import(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import mod` imports the module pkg.mod; `from mod import name`
            # imports mod: both are kept, and the caller keeps what exists.
            found.append(Import(base, node.lineno))
            found += [Import(f"{base}.{alias.name}", node.lineno) for alias in node.names]
    return found


def build_graph(root: Path, packages: Iterable[str] = PACKAGES) -> Graph:
    """The import graph of the project under ``root``."""
    packages = tuple(packages)
    files = module_files(root, packages)
    graph = Graph({name: {} for name in files}, {name: {} for name in files})
    for name, path in files.items():
        for imp in imports_of(name, path, path.name == "__init__.py"):
            if imp.target in files:
                if imp.target != name:
                    graph.inside[name].setdefault(imp.target, imp.line)
            elif imp.target.partition(".")[0] not in packages:
                graph.outside[name].setdefault(imp.target.partition(".")[0], imp.line)
    return graph


def cycles(graph: Graph) -> list[list[str]]:
    """Every strongly connected set of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.inside[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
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

    for node in sorted(graph.inside):
        if node not in index:
            visit(node)
    return found


def layer_violations(graph: Graph, rules: Mapping[str, frozenset[str]] = MAY_IMPORT) -> list[str]:
    """``module:line imports target`` for each import of a package its rule does not allow."""
    found = []
    for name, targets in sorted(graph.inside.items()):
        allowed = rules.get(name.partition(".")[0])
        if allowed is None:
            continue
        for target, line in sorted(targets.items()):
            if target.partition(".")[0] not in allowed:
                found.append(f"{name}:{line} imports {target}")
    return found


def closure(graph: Graph, start: str) -> set[str]:
    """``start`` and every project module it imports, directly or not."""
    seen = {start}
    todo = [start]
    while todo:
        for nxt in graph.inside[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def non_stdlib(graph: Graph, start: str) -> list[str]:
    """``module:line imports name`` for each outside import, reachable from ``start``, that
    is not in the standard library."""
    found = []
    for name in sorted(closure(graph, start)):
        for top, line in sorted(graph.outside[name].items()):
            if top not in sys.stdlib_module_names and top != "__future__":
                found.append(f"{name}:{line} imports {top}")
    return found


def named_paths(markdown: str) -> set[str]:
    """Every repository path a Markdown page names in backticks (``pkg/mod.py``, ``pkg/``).

    A path is a backticked word with a ``/`` that ends in a file suffix or a ``/``;
    absolute paths (outside the repository) are left out.
    """
    found = set()
    for word in re.findall(r"`([^`\s]+)`", markdown):
        if "/" in word and not word.startswith("/") and re.search(r"(\.\w+|/)$", word):
            found.add(word)
    return found


def missing_paths(root: Path, markdown: str) -> list[str]:
    """The paths :func:`named_paths` finds that do not exist under ``root``."""
    return sorted(p for p in named_paths(markdown) if not (root / p).exists())


# --- the project ------------------------------------------------------------------------


GRAPH = build_graph(REPO)


def test_the_graph_covers_every_package_and_sees_lazy_imports() -> None:
    for package in PACKAGES:
        assert package in GRAPH.inside
    assert "lab.harness" in GRAPH.inside and "cloud_pool.fleet" in GRAPH.inside
    # common/config.py imports `from common import defaults`: the module, not the package.
    assert "common.defaults" in GRAPH.inside["common.config"]
    # telemetry.analyze imports matplotlib inside a function only.
    assert "matplotlib" in GRAPH.outside["telemetry.analyze"]


def test_no_import_cycle_anywhere() -> None:
    assert cycles(GRAPH) == []


def test_product_packages_import_only_the_packages_below_them_and_never_the_lab() -> None:
    assert layer_violations(GRAPH) == []


def test_the_fake_drive_needs_only_the_standard_library() -> None:
    for module in STDLIB_ONLY:
        reached = closure(GRAPH, module)
        assert "lab.plant" in reached  # the walk follows project imports for real
        assert non_stdlib(GRAPH, module) == []


def test_the_fake_drive_loads_only_the_standard_library_when_run() -> None:
    """The same, by importing it in a fresh interpreter and listing what got loaded."""
    probe = (
        "import json, sys\n"
        "before = set(sys.modules)\n"
        "import lab.fake_drive\n"
        "print(json.dumps(sorted({m.partition('.')[0] for m in set(sys.modules) - before})))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    loaded = set(json.loads(done.stdout))
    assert "lab" in loaded  # the probe saw the import happen
    foreign = loaded - set(sys.stdlib_module_names) - set(PACKAGES) - {"_virtualenv"}
    assert foreign == set()


def test_every_path_the_architecture_page_names_exists() -> None:
    text = ARCHITECTURE.read_text(encoding="utf-8")
    assert len(named_paths(text)) > 30  # the reader found the map's paths
    assert missing_paths(REPO, text) == []


def test_the_concept_map_names_the_file_of_each_concept() -> None:
    text = ARCHITECTURE.read_text(encoding="utf-8")
    concept_map = text.partition("## Where each concept lives")[2].partition("\n## ")[0]
    assert CONCEPT_FILES - named_paths(concept_map) == set()


# --- the checks can fail ----------------------------------------------------------------


def plant_tree(root: Path, files: Mapping[str, str]) -> Path:
    """A made-up project: ``{"pkg/mod.py": source}``, with the packages' ``__init__.py``."""
    for relative, source in files.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        for parent in path.relative_to(root).parents:
            if parent != Path("."):
                (root / parent / "__init__.py").touch()
        path.write_text(source)
    return root


def test_a_planted_cycle_through_a_function_level_import_is_found(tmp_path: Path) -> None:
    root = plant_tree(
        tmp_path,
        {
            "lab/a.py": "from lab.b import thing\n",
            "lab/b.py": "def thing():\n    from . import c\n",
            "lab/c.py": "import lab.a\n",
            "lab/d.py": "import lab.a\n",
        },
    )
    assert cycles(build_graph(root, ("lab",))) == [["lab.a", "lab.b", "lab.c"]]


def test_a_planted_import_of_the_lab_from_the_product_is_reported(tmp_path: Path) -> None:
    root = plant_tree(
        tmp_path,
        {
            "lab/plant.py": "",
            "common/ok.py": "import json\n",
            "cloud_pool/bad.py": "import os\n\ndef f():\n    from lab.plant import BallBeam\n",
            "edge_daemon/worse.py": "from cloud_pool import bad\n",
        },
    )
    graph = build_graph(root, ("common", "edge_daemon", "cloud_pool", "lab"))
    # `from cloud_pool import bad` runs cloud_pool/__init__.py too: both are imports.
    assert layer_violations(graph) == [
        "cloud_pool.bad:4 imports lab.plant",
        "edge_daemon.worse:1 imports cloud_pool",
        "edge_daemon.worse:1 imports cloud_pool.bad",
    ]


def test_a_planted_heavy_import_behind_the_fake_drive_is_reported(tmp_path: Path) -> None:
    root = plant_tree(
        tmp_path,
        {
            "lab/fake_drive.py": "import os\nfrom lab.plant import X\n",
            "lab/plant.py": "import math\n\ndef f():\n    import numpy\n",
        },
    )
    assert non_stdlib(build_graph(root, ("lab",)), "lab.fake_drive") == [
        "lab.plant:4 imports numpy"
    ]


def test_a_planted_stale_path_on_the_page_is_reported(tmp_path: Path) -> None:
    root = plant_tree(tmp_path, {"common/bind.py": ""})
    page = (
        "| bind | `common/bind.py` |\n| window | `cloud_pool/hankel.py` (moved) |\n"
        "| docs | `docs/gone.md`, `lab/` |\n"
        "| not paths | `N`, `2N + j`, `/etc/dpccs/cloud.toml` |\n"
    )
    assert missing_paths(root, page) == ["cloud_pool/hankel.py", "docs/gone.md", "lab/"]
