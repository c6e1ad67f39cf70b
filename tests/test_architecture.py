"""The house rules of DESIGN.md section 3, read off the source with `ast`.

Every import counts: module level, inside functions and under ``if TYPE_CHECKING``.
An edge goes to the module an import names (``from pgflow_cli.flow import X`` names the
package ``pgflow_cli.flow``, that is its ``__init__``; ``from pgflow_cli.flow import kernel``
names the submodule). Each rule is also run on a small made-up tree that breaks it,
so a checker that could not fail would fail here.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "pgflow_cli"
MAX_LINES = 500  # DESIGN.md: "no module over ~500 lines"

# module -> the prefixes of our modules it may import (empty: nothing of ours)
CONFINED = {
    "pgflow_cli.scenario.models": (),
    "pgflow_cli.loop": (),
}
CONFINED_PACKAGES = {"pgflow_cli.flow": ("pgflow_cli.flow",)}
NEVER_SIM = ("pgflow_cli.fly", "pgflow_cli.mocap", "pgflow_cli.report", "pgflow_cli.arena", "pgflow_cli.fake_tello")
SIM = "pgflow_cli.sim"


@dataclass(frozen=True)
class Import:
    """One import statement's target: the module named and the names taken from it."""

    source: str      # the importing module (dotted), or a test file's name
    target: str      # the dotted module the statement names
    names: tuple[str, ...]
    line: int


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted name -> file for every module of ``package`` under ``root``."""
    return {module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}


def imports_of(path: Path, name: str, known: set[str]) -> list[Import]:
    """Every import in one file, relative ones resolved; only targets in ``known`` are kept."""
    is_package = path.name == "__init__.py"
    here = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    found.append(Import(name, alias.name, (), node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target not in known:
                continue
            taken = tuple(a.name for a in node.names)
            submodules = [n for n in taken if f"{target}.{n}" in known]
            for n in submodules:
                found.append(Import(name, f"{target}.{n}", (), node.lineno))
            rest = tuple(n for n in taken if n not in submodules)
            if rest or not submodules:
                found.append(Import(name, target, rest, node.lineno))
    return found


def graph(root: Path, package: str = PACKAGE) -> tuple[dict[str, Path], list[Import]]:
    files = modules(root, package)
    known = set(files)
    edges = [imp for name, path in files.items() for imp in imports_of(path, name, known)]
    return files, edges


def cycles(edges: list[Import]) -> list[list[str]]:
    """The strongly connected components with more than one module, or a module importing itself."""
    succ: dict[str, set[str]] = {}
    for e in edges:
        succ.setdefault(e.source, set()).add(e.target)
        succ.setdefault(e.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan; the graphs here are a few dozen modules deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(succ[v]):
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
            if len(component) > 1 or v in succ[v]:
                found.append(sorted(component))

    for v in sorted(succ):
        if v not in index:
            visit(v)
    return found


def confinement_breaks(edges: list[Import]) -> list[str]:
    broken = []
    for e in edges:
        rules = [allowed for mod, allowed in CONFINED.items() if e.source == mod]
        rules += [allowed for pkg, allowed in CONFINED_PACKAGES.items()
                  if e.source == pkg or e.source.startswith(pkg + ".")]
        for allowed in rules:
            if not any(e.target == a or e.target.startswith(a + ".") for a in allowed):
                broken.append(f"{e.source}:{e.line} imports {e.target}")
        if (e.source in NEVER_SIM or e.source.startswith(tuple(m + "." for m in NEVER_SIM))) and \
                (e.target == SIM or e.target.startswith(SIM + ".")):
            broken.append(f"{e.source}:{e.line} imports {e.target}")
    return broken


def private_imports(edges: list[Import]) -> list[str]:
    return [f"{e.source}:{e.line} takes {n} from {e.target}" for e in edges for n in e.names
            if n.startswith("_") and not (n.startswith("__") and n.endswith("__"))]


def long_modules(files: dict[str, Path], limit: int = MAX_LINES) -> list[str]:
    return [f"{name}: {n} lines" for name, path in files.items()
            if (n := len(path.read_text(encoding="utf-8").splitlines())) > limit]


def test_imports_form_no_cycle():
    _, edges = graph(REPO)
    assert cycles(edges) == []


def test_models_loop_and_flow_stay_confined_and_nothing_outside_sim_imports_it():
    _, edges = graph(REPO)
    assert confinement_breaks(edges) == []


def test_no_underscored_name_crosses_a_module_boundary():
    files, edges = graph(REPO)
    known = set(files)
    test_edges = [imp for path in sorted((REPO / "tests").glob("*.py"))
                  for imp in imports_of(path, f"tests.{path.stem}", known)]
    assert private_imports(edges + test_edges) == []


def test_no_module_is_over_the_size_limit():
    files, _ = graph(REPO)
    assert long_modules(files) == []


# --- the checkers themselves, on trees that break each rule ---------------------------------------

def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / PACKAGE / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_a_function_local_import_cycle_is_found(tmp_path):
    root = _tree(tmp_path, {
        "__init__.py": "",
        "a.py": "from pgflow_cli import b\n",
        "b.py": "def f():\n    from pgflow_cli.a import g\n",
    })
    assert cycles(graph(root)[1]) == [["pgflow_cli.a", "pgflow_cli.b"]]


def test_a_type_checking_cycle_through_a_package_init_is_found(tmp_path):
    root = _tree(tmp_path, {
        "__init__.py": "",
        "geo/__init__.py": "from .scene import mesh\n",
        "geo/scene.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                        "    from pgflow_cli.scen import Scenario\n",
        "scen/__init__.py": "from .load import load\n",
        "scen/load.py": "from ..geo import mesh\n",
    })
    assert cycles(graph(root)[1]) == [["pgflow_cli.geo", "pgflow_cli.geo.scene", "pgflow_cli.scen",
                                       "pgflow_cli.scen.load"]]


@pytest.mark.parametrize("source, text", [
    ("scenario/models.py", "from pgflow_cli.geometry import x\n"),
    ("loop.py", "def f():\n    import pgflow_cli.geometry\n"),
    ("flow/kernel.py", "from ..geometry import x\n"),
    ("fly.py", "from pgflow_cli.sim import SimulatedDrones\n"),
    ("report.py", "def f():\n    from pgflow_cli import sim\n"),
])
def test_each_confinement_break_is_found(tmp_path, source, text):
    root = _tree(tmp_path, {"__init__.py": "", "scenario/__init__.py": "", "flow/__init__.py": "",
                            "geometry.py": "x = 1\n", "sim.py": "SimulatedDrones = 1\n", source: text})
    assert len(confinement_breaks(graph(root)[1])) == 1


def test_an_underscored_import_is_found_but_a_dunder_is_not(tmp_path):
    root = _tree(tmp_path, {"__init__.py": "__version__ = '1'\n", "k.py": "_kernel = 1\n",
                            "s.py": "from pgflow_cli import __version__\nfrom .k import _kernel\n"})
    assert private_imports(graph(root)[1]) == ["pgflow_cli.s:2 takes _kernel from pgflow_cli.k"]


def test_a_long_module_is_found(tmp_path):
    root = _tree(tmp_path, {"__init__.py": "", "big.py": "x = 1\n" * (MAX_LINES + 1)})
    assert long_modules(graph(root)[0]) == [f"pgflow_cli.big: {MAX_LINES + 1} lines"]
