"""The architecture, checked from the source: imports, packaging, one definition of each thing.

Every ``*.py`` under ``ngsc/``, ``study/`` and ``analysis/`` (and ``protocols/``,
installed as the package ``study.protocols``) is parsed with `ast`; nothing
is imported. Every import statement counts, also one inside a function (a
lazy import is still a dependency); only an import under ``if TYPE_CHECKING:``
(or ``if typing.TYPE_CHECKING:``) is left out, since it never runs.

- no import cycle between modules, nor between packages (each subpackage of
  `study` one node, `study.errors` and `study.strict` their own nodes, `ngsc`
  one node, `analysis` one node);
- `ngsc` imports nothing of `study` or `analysis`;
- each package imports only what its ``__init__`` docstring allows (`ALLOWED`),
  and every package ``__init__`` but those that compose a package imports
  nothing of the project;
- ``pyproject.toml``'s list of packages is the tree's;
- one `FloatArray`, one angle wrap (`ngsc.geometry.wrap_angle`), and every
  error class in its package's ``errors.py``.
"""

from __future__ import annotations

import ast
import itertools
import re
import sys
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: the project's top-level packages, each a folder of the repository
TOP_PACKAGES = ("ngsc", "study", "analysis")
#: packages installed from another folder (``[tool.setuptools.package-dir]``)
EXTRA_PACKAGE_DIRS = {"study.protocols": "protocols"}
#: study's top-level modules, each its own node of the package graph
STUDY_TOP_MODULES = ("study.errors", "study.strict")


# --------------------------------------------------------------------------- source


@dataclass(frozen=True)
class Import:
    """One project-internal dependency: ``importer`` imports ``target`` (both module names)."""

    importer: str
    target: str
    path: str  # relative to the repository
    line: int
    text: str  # the import statement as written

    def where(self) -> str:
        return f"{self.path}:{self.line} `{self.text}`"


def _module_files() -> dict[str, Path]:
    """Every module of the project by dotted name (a package by its ``__init__.py``)."""
    roots = {name: REPO / name for name in TOP_PACKAGES}
    roots.update({name: REPO / folder for name, folder in EXTRA_PACKAGE_DIRS.items()})
    modules: dict[str, Path] = {}
    for name, root in roots.items():
        for path in sorted(root.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if "__pycache__" in parts:
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([name, *parts])] = path
    return modules


MODULES = _module_files()


def _is_package(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def _rel(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


@cache
def _tree(module: str) -> ast.Module:
    path = MODULES[module]
    return ast.parse(_source(module), filename=str(path))


@cache
def _source(module: str) -> str:
    return MODULES[module].read_text(encoding="utf-8")


def _lines(module: str) -> list[str]:
    return _source(module).splitlines()


def _is_type_checking(test: ast.expr) -> bool:
    """``TYPE_CHECKING`` or ``typing.TYPE_CHECKING`` (also ``typing_extensions.``)."""
    if isinstance(test, ast.Name):
        return test.id == "TYPE_CHECKING"
    return isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"


def _import_nodes(
    node: ast.AST, type_checking: bool = False
) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement under ``node``, at any depth, and whether it is type-checking only."""
    if isinstance(node, ast.Import | ast.ImportFrom):
        yield node, type_checking
        return
    if isinstance(node, ast.If) and _is_type_checking(node.test):
        for statement in node.body:
            yield from _import_nodes(statement, True)
        for statement in node.orelse:
            yield from _import_nodes(statement, type_checking)
        return
    for child in ast.iter_child_nodes(node):
        yield from _import_nodes(child, type_checking)


def _statement_text(module: str, node: ast.stmt) -> str:
    text = ast.get_source_segment(_source(module), node) or ast.unparse(node)
    return " ".join(text.split())


def _base_package(module: str, level: int) -> str:
    """The package a relative import of ``level`` dots in ``module`` starts from."""
    package = module if _is_package(module) else module.rpartition(".")[0]
    for _ in range(level - 1):
        package = package.rpartition(".")[0]
    return package


def _resolve(name: str) -> str | None:
    """``name`` if it is a module of the project, else its longest prefix that is; None if none."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in MODULES:
            return candidate
    return None


def _is_project(name: str) -> bool:
    return name.split(".")[0] in TOP_PACKAGES


@dataclass(frozen=True)
class Scan:
    imports: tuple[Import, ...]  # project-internal, resolved, run-time
    type_checking: tuple[Import, ...]  # project-internal, under ``if TYPE_CHECKING:``
    unresolved: tuple[Import, ...]  # names a project package but no module of it


@cache
def scan() -> Scan:
    imports: list[Import] = []
    type_checking: list[Import] = []
    unresolved: list[Import] = []
    for module, path in MODULES.items():
        for node, tc in _import_nodes(_tree(module)):
            text = _statement_text(module, node)
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    package = _base_package(module, node.level)
                    base = f"{package}.{base}" if base else package
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    names.append(sub if alias.name != "*" and sub in MODULES else base)
            for name in names:
                if not _is_project(name):
                    continue
                target = _resolve(name)
                if target != name:
                    unresolved.append(Import(module, name, _rel(path), node.lineno, text))
                    continue
                found = Import(module, target, _rel(path), node.lineno, text)
                if tc:
                    type_checking.append(found)
                else:
                    imports.append(found)
    # One entry per (statement, target): ``from m import a, b`` is one dependency.
    return Scan(
        tuple(dict.fromkeys(imports)),
        tuple(dict.fromkeys(type_checking)),
        tuple(dict.fromkeys(unresolved)),
    )


def package_of(module: str) -> str:
    """The node of the package graph that ``module`` belongs to."""
    top = module.split(".")[0]
    if top != "study" or module == "study":
        return top
    if module in STUDY_TOP_MODULES:
        return module
    parts = module.split(".")
    return ".".join(parts[:2])


# --------------------------------------------------------------------------- cycles


def find_cycles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """One shortest cycle per strongly connected component of ``graph`` (node -> its imports).

    Each cycle is a list of nodes starting and ending with the same node
    (``["a", "b", "a"]``: a imports b, b imports a), rotated to start at its
    smallest node; an empty list if the graph has no cycle.
    """
    edges: dict[str, set[str]] = {node: set(targets) for node, targets in graph.items()}
    for targets in list(edges.values()):
        for t in targets:
            edges.setdefault(t, set())

    # Tarjan's strongly connected components, iteratively.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[set[str]] = []
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = set()
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.add(member)
                        if member == node:
                            break
                    components.append(component)
            elif child not in index:
                index[child] = low[child] = counter
                counter += 1
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(edges[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])

    cycles: list[list[str]] = []
    for component in components:
        start = min(component)
        if len(component) == 1 and start not in edges[start]:
            continue
        # Shortest way back to ``start`` inside the component (breadth first).
        previous: dict[str, str] = {}
        frontier = [start]
        found = start in edges[start]
        while frontier and not found:
            following: list[str] = []
            for node in frontier:
                for child in sorted(edges[node] & component):
                    if child == start:
                        previous[start] = node
                        found = True
                        break
                    if child not in previous:
                        previous[child] = node
                        following.append(child)
                if found:
                    break
            frontier = following
        if start in edges[start] and start not in previous:
            cycles.append([start, start])
            continue
        path = [start]
        node = previous[start]
        while node != start:
            path.append(node)
            node = previous[node]
        path.append(start)
        path.reverse()
        cycles.append(path)
    return sorted(cycles)


def format_cycle(cycle: list[str]) -> str:
    return " -> ".join(cycle)


def _cycle_report(
    cycles: list[list[str]], edge_imports: Mapping[tuple[str, str], list[Import]]
) -> str:
    lines = []
    for cycle in cycles:
        lines.append(format_cycle(cycle))
        for a, b in itertools.pairwise(cycle):
            first = edge_imports[a, b][0]
            lines.append(f"    {a} -> {b}: {first.where()}")
    return "\n".join(lines)


def module_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], list[Import]]]:
    graph: dict[str, set[str]] = {module: set() for module in MODULES}
    edge_imports: dict[tuple[str, str], list[Import]] = {}
    for imp in scan().imports:
        graph[imp.importer].add(imp.target)
        edge_imports.setdefault((imp.importer, imp.target), []).append(imp)
    return graph, edge_imports


def package_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], list[Import]]]:
    graph: dict[str, set[str]] = {package_of(module): set() for module in MODULES}
    edge_imports: dict[tuple[str, str], list[Import]] = {}
    for imp in scan().imports:
        a, b = package_of(imp.importer), package_of(imp.target)
        if a == b:
            continue
        graph[a].add(b)
        edge_imports.setdefault((a, b), []).append(imp)
    return graph, edge_imports


def test_cycle_detector_finds_a_planted_cycle() -> None:
    graph = {"d": {"a"}, "a": {"b"}, "b": {"c"}, "c": {"a", "e"}, "e": set()}
    assert find_cycles(graph) == [["a", "b", "c", "a"]]
    assert format_cycle(find_cycles(graph)[0]) == "a -> b -> c -> a"
    assert find_cycles({"x": {"x"}, "y": set()}) == [["x", "x"]]
    assert find_cycles({"p": {"q"}, "q": {"p"}, "r": {"s"}, "s": {"r"}}) == [
        ["p", "q", "p"],
        ["r", "s", "r"],
    ]
    assert find_cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_the_scan_sees_the_tree() -> None:
    """The scan found the packages and their imports; every project import names a module."""
    for name in (*TOP_PACKAGES, *STUDY_TOP_MODULES, "study.record.schema", "study.protocols"):
        assert name in MODULES, f"{name} not found under {REPO}"
    assert scan().imports, "no project-internal import found: the scan is broken"
    bad = [f"{imp.where()}: no module {imp.target}" for imp in scan().unresolved]
    assert not bad, "imports of the project that name no module of it:\n" + "\n".join(bad)


def test_no_import_cycle_between_modules() -> None:
    graph, edge_imports = module_graph()
    cycles = find_cycles(graph)
    assert not cycles, "import cycles between modules:\n" + _cycle_report(cycles, edge_imports)


def test_no_import_cycle_between_packages() -> None:
    graph, edge_imports = package_graph()
    cycles = find_cycles(graph)
    assert not cycles, "import cycles between packages:\n" + _cycle_report(cycles, edge_imports)


#: package ``__init__`` modules that compose their package and may import (their own modules)
COMPOSING_INITS = ("ngsc", "analysis", "study.cli")


def test_package_inits_import_nothing_of_the_project() -> None:
    """A package's ``__init__`` is a docstring (study's adds ``__version__``): no edge, no cycle."""
    bad = [
        imp.where()
        for imp in scan().imports
        if _is_package(imp.importer) and imp.importer not in COMPOSING_INITS
    ]
    assert not bad, "package __init__ modules importing the project:\n" + "\n".join(bad)


# --------------------------------------------------------------------------- layers


def test_ngsc_imports_nothing_of_study_or_analysis() -> None:
    bad = [
        f"{imp.importer} imports {imp.target}: {imp.where()}"
        for imp in scan().imports
        if package_of(imp.importer) == "ngsc" and package_of(imp.target) != "ngsc"
    ]
    assert not bad, "ngsc must import nothing of study or analysis:\n" + "\n".join(bad)


@dataclass(frozen=True)
class Rule:
    """Which modules of other packages a package may import: ``allow`` minus ``deny`` (prefixes)."""

    allow: tuple[str, ...] = ()
    deny: tuple[str, ...] = ()

    def permits(self, target: str) -> bool:
        def under(prefixes: tuple[str, ...]) -> bool:
            return any(target == p or target.startswith(p + ".") for p in prefixes)

        return under(self.allow) and not under(self.deny)


ANYTHING = Rule(allow=TOP_PACKAGES)

#: the rules of the packages' ``__init__`` docstrings (project-internal imports only)
ALLOWED: dict[str, Rule] = {
    "study": Rule(),
    "study.errors": Rule(),
    "study.strict": Rule(),
    "study.protocols": Rule(),
    "study.devices": Rule(("ngsc", "study.errors", "study.strict")),
    "study.sim": Rule(("ngsc", "study.errors", "study.strict")),
    "study.participants": Rule(
        ("ngsc", "study.devices", "study.errors", "study.sim.camera", "study.sim.ik")
    ),
    "study.record": Rule(("ngsc", "study.errors")),
    "study.config": Rule(
        (
            "ngsc",
            "study.errors",
            "study.strict",
            "study.devices.mapping",
            "study.sim.camera",
            "study.participants.traits",
        )
    ),
    "study.design": Rule(("study.config", "study.errors")),
    "study.runtime": Rule(("study", "ngsc", "analysis"), deny=("study.cli", "study.web")),
    "study.calibration": Rule(("study", "ngsc", "analysis"), deny=("study.cli", "study.web")),
    "study.web": Rule(
        (
            "ngsc",
            "study.errors",
            "study.strict",
            "study.record",
            "study.config",
            "study.design",
            "study.runtime",
        )
    ),
    "study.cli": ANYTHING,
    "analysis": Rule(("study.record.schema",)),
    "ngsc": Rule(),
}


def _ancestor_leaf(importer: str, target: str) -> bool:
    """``target`` is a package holding ``importer`` and its ``__init__`` imports nothing.

    Python runs it before ``importer`` anyway (``from study import __version__``),
    and, importing nothing, it adds no dependency.
    """
    return (
        importer.startswith(target + ".")
        and _is_package(target)
        and not any(imp.importer == target for imp in scan().imports)
    )


def test_every_package_has_a_rule() -> None:
    packages = {package_of(module) for module in MODULES}
    assert packages == set(ALLOWED), (
        f"packages without a rule: {sorted(packages - set(ALLOWED))}; "
        f"rules without a package: {sorted(set(ALLOWED) - packages)}"
    )


def test_each_package_imports_only_what_its_docstring_allows() -> None:
    bad = []
    for imp in scan().imports:
        a, b = package_of(imp.importer), package_of(imp.target)
        if a == b or ALLOWED[a].permits(imp.target) or _ancestor_leaf(imp.importer, imp.target):
            continue
        bad.append(f"{imp.importer} (package {a}) may not import {imp.target}: {imp.where()}")
    assert not bad, "imports the layers forbid:\n" + "\n".join(bad)


def test_the_schema_imports_only_the_standard_library_and_sqlalchemy() -> None:
    """`analysis` reads `study.record.schema`, so the schema pulls in nothing of the study."""
    module = "study.record.schema"
    roots: dict[str, list[str]] = {}
    for node, _ in _import_nodes(_tree(module)):
        if isinstance(node, ast.ImportFrom) and node.level:
            root = "." * node.level + (node.module or "")
            roots.setdefault(root, []).append(f"line {node.lineno}")
            continue
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
        for name in names:
            assert name is not None
            roots.setdefault(name.split(".")[0], []).append(f"line {node.lineno}")
    allowed = set(sys.stdlib_module_names) | {"sqlalchemy"}
    bad = {root: where for root, where in roots.items() if root not in allowed}
    assert "sqlalchemy" in roots, f"{_rel(MODULES[module])} imports no sqlalchemy: {roots}"
    assert not bad, f"{_rel(MODULES[module])} imports beyond stdlib and sqlalchemy: {bad}"


def test_study_subpackages_write_their_rule_in_their_docstring() -> None:
    missing = []
    for module in sorted(MODULES):
        if package_of(module) != module or not module.startswith("study."):
            continue
        if not _is_package(module) or not MODULES[module].is_relative_to(REPO / "study"):
            continue
        doc = " ".join((ast.get_docstring(_tree(module)) or "").split())
        if "May import" not in doc:
            missing.append(_rel(MODULES[module]))
    assert not missing, "subpackage docstrings without a 'May import' rule: " + ", ".join(missing)


# --------------------------------------------------------------------------- packaging


def test_the_packaging_list_is_the_tree() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    setuptools = config["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    package_dir = setuptools.get("package-dir", {})
    assert package_dir == EXTRA_PACKAGE_DIRS, (
        f"[tool.setuptools.package-dir] is {package_dir}, expected {EXTRA_PACKAGE_DIRS}"
    )
    protocols = REPO / package_dir["study.protocols"]
    assert protocols.is_dir(), f"{protocols} (study.protocols) does not exist"
    assert (protocols / "ngsc_2020.toml").is_file(), f"{protocols} holds no ngsc_2020.toml"

    tree = {
        ".".join(init.parent.relative_to(REPO).parts)
        for top in TOP_PACKAGES
        for init in (REPO / top).rglob("__init__.py")
        if "__pycache__" not in init.parts
    } | set(package_dir)
    assert listed == tree, (
        f"in pyproject.toml, not in the tree: {sorted(listed - tree)}; "
        f"in the tree, not in pyproject.toml: {sorted(tree - listed)}"
    )
    # A folder of modules without ``__init__.py`` would be left out of the wheel.
    orphans = sorted(
        _rel(d)
        for top in TOP_PACKAGES
        for d in {p.parent for p in (REPO / top).rglob("*.py")}
        if "__pycache__" not in d.parts and not (d / "__init__.py").is_file()
    )
    assert not orphans, f"folders of modules without __init__.py: {orphans}"


# --------------------------------------------------------------------------- one of each


def test_one_float_array() -> None:
    definitions = []
    for module in MODULES:
        for node in ast.walk(_tree(module)):
            targets: list[ast.expr] = []
            if isinstance(node, ast.Assign):
                targets = node.targets
            elif isinstance(node, ast.AnnAssign) and node.value is not None:
                targets = [node.target]
            elif type(node).__name__ == "TypeAlias":  # ``type FloatArray = ...`` (3.12)
                targets = [getattr(node, "name")]  # noqa: B009
            if any(isinstance(t, ast.Name) and t.id == "FloatArray" for t in targets):
                definitions.append(f"{_rel(MODULES[module])}:{getattr(node, 'lineno', '?')}")
    assert len(definitions) == 1 and definitions[0].startswith("ngsc/types.py:"), (
        f"FloatArray must be defined once, in ngsc/types.py; defined at: {definitions}"
    )


#: an angle taken modulo a (half or full) turn
_WRAP = re.compile(r"%\s*\(?\s*(?:2(?:\.0*)?\s*\*\s*)?(?:(?:math|np|numpy)\.)?(?:pi|tau)\b")

#: (file, function, line) that may take an angle modulo a turn, and why
_WRAP_ALLOWED = {
    # Not a wrap into [-pi, pi): the arc length of a detour around the pole,
    # counter-clockwise or clockwise, must be the positive angle in [0, 2 pi).
    (
        "study/participants/behaviour.py",
        "_detour_length",
        "arc = ((end - start) * side) % (2.0 * math.pi)",
    ),
}


def _enclosing_function(module: str, line: int) -> str | None:
    name = None
    for node in ast.walk(_tree(module)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            end = node.end_lineno or node.lineno
            if node.lineno <= line <= end:
                name = node.name  # ast.walk is breadth first: the innermost comes last
    return name


def test_one_angle_wrap() -> None:
    """Angles are wrapped by `ngsc.geometry.wrap_angle` only."""
    bad = []
    allowed_seen: dict[tuple[str, str, str], int] = {}
    for module in sorted(MODULES):
        path = _rel(MODULES[module])
        if path == "ngsc/geometry.py":
            continue
        for number, line in enumerate(_lines(module), start=1):
            if not _WRAP.search(line.split("#")[0]):
                continue
            key = (path, _enclosing_function(module, number) or "", line.strip())
            if key in _WRAP_ALLOWED:
                allowed_seen[key] = allowed_seen.get(key, 0) + 1
                if allowed_seen[key] == 1:
                    continue
            bad.append(f"{path}:{number} `{line.strip()}` (use ngsc.geometry.wrap_angle)")
    assert not bad, "angles wrapped outside ngsc/geometry.py:\n" + "\n".join(bad)


def _is_error_class(node: ast.ClassDef) -> bool:
    def base_name(base: ast.expr) -> str:
        if isinstance(base, ast.Attribute):
            return base.attr
        return base.id if isinstance(base, ast.Name) else ""

    bases = [base_name(b) for b in node.bases]
    return node.name.endswith("Error") or any(
        b in ("Exception", "BaseException") or b.endswith("Error") for b in bases
    )


def test_errors_live_in_the_errors_modules() -> None:
    bad = []
    for module in sorted(MODULES):
        home = f"{module.split('.')[0]}.errors"
        if module == home:
            continue
        for node in ast.walk(_tree(module)):
            if isinstance(node, ast.ClassDef) and _is_error_class(node):
                bad.append(
                    f"{_rel(MODULES[module])}:{node.lineno} class {node.name} "
                    f"(belongs in {_rel(MODULES[home])})"
                )
    assert not bad, "error classes outside the errors modules:\n" + "\n".join(bad)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_rule_table_names_real_modules(package: str) -> None:
    """A rule naming a module that does not exist would allow nothing and hide a typo."""
    for prefix in (*ALLOWED[package].allow, *ALLOWED[package].deny):
        assert prefix in MODULES, f"the rule of {package} names {prefix}, which is no module"
