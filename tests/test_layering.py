"""The package's floors import downward only, and no module reaches itself round a circle of imports.

``LAYERS`` is the house plan of docs/architecture.md, bottom floor first. Every import the package writes is
read with ``ast`` (module level and inside functions, relative and absolute, ``import a.b`` and
``from a import b``) and must go to its own floor or one below. Importing ``a.b.c`` also runs the ``__init__``
of ``a`` and ``a.b``, so a package's ``__init__`` may sit no higher than the modules inside it. The checks are
functions of module sources, so the last tests feed them a made-up package with a circle and an upward import.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "pdvla_generate"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

# Bottom floor first. ``name.*`` is the package ``name`` and everything below it, a bare name that module only;
# the most specific pattern decides (``pdvla_generate.*`` catches the top-level engine modules).
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("engine", ("pdvla_generate.*",)),
    ("vla", ("pdvla_generate.vla.*",)),
    ("sim tasks", ("pdvla_generate.sim", "pdvla_generate.sim.env", "pdvla_generate.sim.episodes",
                   "pdvla_generate.sim.so101", "pdvla_generate.sim.aloha", "pdvla_generate.sim.metaworld",
                   "pdvla_generate.sim.libero",
                   "pdvla_generate.sim.tasks")),
    ("lerobot", ("pdvla_generate.lerobot.*",)),
    ("policies", ("pdvla_generate.policies",)),
    ("sim", ("pdvla_generate.sim.*",)),
    ("bench", ("pdvla_generate.bench.*",)),
    ("deploy", ("pdvla_generate.deploy.*",)),
    ("cli", ("pdvla_generate.cli", "pdvla_generate.demo")),
)  # fmt: skip


@dataclass(frozen=True)
class Source:
    text: str
    is_package: bool  # an ``__init__.py``: relative imports start from the package itself
    path: str = ""


@dataclass(frozen=True)
class Import:
    source: str
    target: str
    line: int


def package_sources(root: Path = ROOT / "src", package: str = PACKAGE) -> dict[str, Source]:
    """Every module of the package by dotted name."""
    sources = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_package else parts)
        sources[name] = Source(path.read_text(), is_package, str(path.relative_to(root.parent)))
    return sources


def imports(sources: Mapping[str, Source], package: str = PACKAGE) -> list[Import]:
    """The imports of the package's own modules that each module writes, wherever in the module it writes them."""
    found = []
    for name, source in sources.items():
        here = name.split(".") if source.is_package else name.split(".")[:-1]
        for node in ast.walk(ast.parse(source.text)):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = here[: len(here) - node.level + 1] if node.level else []
                module = ".".join([*base, *([node.module] if node.module else [])])
                targets = [module, *(f"{module}.{a.name}" for a in node.names if f"{module}.{a.name}" in sources)]
            for target in targets:
                if target.split(".")[0] == package and target != name:
                    found.append(Import(name, target, node.lineno))
    return found


def layer_of(module: str, layers: Sequence[tuple[str, Sequence[str]]] = LAYERS) -> int:
    """Index of the module's floor: the most specific pattern that matches it (an exact name beats ``.*``)."""
    best, floor = -1.0, None
    for index, (_, patterns) in enumerate(layers):
        for pattern in patterns:
            base = pattern.removesuffix(".*")
            exact = base == pattern
            if module == base or (not exact and module.startswith(base + ".")):
                score = len(base) + (0.5 if exact else 0.0)
                if score > best:
                    best, floor = score, index
    if floor is None:
        raise LookupError(f"{module} is on no floor of LAYERS: add it to the one it belongs to")
    return floor


def upward_imports(
    sources: Mapping[str, Source], layers: Sequence[tuple[str, Sequence[str]]] = LAYERS, package: str = PACKAGE
) -> list[str]:
    """Each import that goes to a higher floor, the packages whose ``__init__`` an import runs included."""
    problems = []
    for imp in imports(sources, package):
        parts = imp.target.split(".")
        runs = [".".join(parts[:depth]) for depth in range(1, len(parts) + 1)]  # a/__init__, a/b/__init__, a.b.c
        low = layer_of(imp.source, layers)
        high = max((layer_of(module, layers) for module in runs if module in sources), default=low)
        if high > low:
            problems.append(
                f"{sources[imp.source].path or imp.source}:{imp.line}: {imp.source} ({layers[low][0]}) imports "
                f"{imp.target} ({layers[high][0]}), a floor above it"
            )
    for name in sources:  # a submodule's import runs its package's __init__ first
        parent = name.rpartition(".")[0]
        if parent in sources and layer_of(parent, layers) > layer_of(name, layers):
            problems.append(f"{parent}/__init__ sits above {name}, so importing {name} runs a higher floor")
    return sorted(set(problems))


def circles(sources: Mapping[str, Source], package: str = PACKAGE) -> list[list[str]]:
    """Every set of modules that import each other round a loop (Tarjan's strongly connected components)."""
    graph: dict[str, set[str]] = {name: set() for name in sources}
    for imp in imports(sources, package):
        if imp.target in sources:
            graph[imp.source].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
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

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


# --- the package -------------------------------------------------------------------------------


def test_no_import_circles():
    found = circles(package_sources())
    assert not found, "modules that import each other round a loop:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_every_import_goes_down_the_floors():
    problems = upward_imports(package_sources())
    assert not problems, "upward imports (move the code down, or the importer up):\n" + "\n".join(problems)


def test_every_floor_holds_a_module():
    sources = package_sources()
    held = {layer_of(name) for name in sources}
    empty = [name for index, (name, _) in enumerate(LAYERS) if index not in held]
    assert not empty, f"floors of LAYERS with no module on them: {empty}"
    named = [p for _, patterns in LAYERS for p in patterns if not p.endswith(".*") and p not in sources]
    assert not named, f"LAYERS names modules that do not exist: {named}"


def test_architecture_page_draws_the_same_floors():
    """docs/architecture.md's table lists the floors of LAYERS, top floor first."""
    rows = re.findall(r"^\|\s*\d+\s*\|\s*([^|]+?)\s*\|", ARCHITECTURE.read_text(), flags=re.MULTILINE)
    assert rows == [name for name, _ in reversed(LAYERS)], f"docs/architecture.md's floors: {rows}"


# --- the checks can fail -----------------------------------------------------------------------


FLOORS = (("low", ("toy.*",)), ("mid", ("toy.mid.*",)), ("high", ("toy.high",)))


def toy(**modules: str) -> dict[str, Source]:
    """A made-up package ``toy``: keyword ``a__b`` is module ``toy.a.b``, ``a__init`` the package ``toy.a``."""
    sources = {"toy": Source("", True)}
    for key, text in modules.items():
        parts = key.split("__")
        is_package = parts[-1] == "init"
        sources[".".join(["toy", *(parts[:-1] if is_package else parts)])] = Source(text, is_package)
    return sources


def test_a_clean_toy_passes():
    sources = toy(base="", mid__init="from .. import base", mid__a="from toy.base import x", high="import toy.mid.a")
    assert circles(sources, "toy") == [] and upward_imports(sources, FLOORS, "toy") == []


def test_a_circle_is_reported_wherever_its_imports_hide():
    sources = toy(
        a="from . import b",  # relative, module level
        b="def f():\n    from toy.c import g\n",  # absolute, inside a function
        c="import toy.a\n",
        d="from .a import x",  # imports into the circle, not part of it
    )
    assert circles(sources, "toy") == [["toy.a", "toy.b", "toy.c"]]


def test_an_upward_import_is_reported():
    sources = toy(base="def f():\n    from .mid.a import y\n", mid__init="", mid__a="", high="")
    expected = "toy.base:2: toy.base (low) imports toy.mid.a (mid), a floor above it"
    assert upward_imports(sources, FLOORS, "toy") == [expected]
    runs_init = toy(base="import toy.mid.a", mid__init="", mid__a="")  # toy.mid.a is low, but its __init__ is not
    floors = (("low", ("toy.*", "toy.mid.a")), ("mid", ("toy.mid",)))
    assert "toy.base (low) imports toy.mid.a (mid)" in upward_imports(runs_init, floors, "toy")[0]
    assert upward_imports(toy(base="import toy.high", high=""), FLOORS, "toy") == [
        "toy.base:1: toy.base (low) imports toy.high (high), a floor above it"
    ]


def test_a_package_init_above_its_modules_is_reported():
    floors = (("low", ("toy.*", "toy.mid.a")), ("mid", ("toy.mid.*",)))
    sources = toy(mid__init="", mid__a="")
    assert upward_imports(sources, floors, "toy") == [
        "toy.mid/__init__ sits above toy.mid.a, so importing toy.mid.a runs a higher floor"
    ]


def test_a_module_on_no_floor_is_named():
    with pytest.raises(LookupError, match="other.module is on no floor"):
        layer_of("other.module", FLOORS)
