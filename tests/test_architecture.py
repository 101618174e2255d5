"""The package's layering, read from its source (``docs/architecture.md``).

Every ``import`` statement counts, function-level ones included: a cycle
through a function-level import is still a cycle a reader has to untangle.
"""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchcbf"
MAX_FUNCTION_LINES = 120
# the applications: reached by the command line, imported by no core module
APPLICATIONS = ("torchcbf.apps", "torchcbf.cli")


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imported(name: str, node: ast.AST, is_package: bool) -> list[str]:
    """The torchcbf modules an import statement of module ``name`` loads.

    ``from pkg import sub`` counts as importing ``pkg.sub`` when ``sub`` is a
    module, and as ``pkg`` otherwise."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    assert isinstance(node, ast.ImportFrom)
    if node.level:
        base = name.split(".") if is_package else name.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join([*base, *([node.module] if node.module else [])])
    else:
        target = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{target}.{alias.name}"
        out.append(sub if sub in MODULES else target)
    return out


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _imported(name, node, path.name == "__init__.py"):
                    if target in MODULES and target != name:
                        graph[name].add(target)
    return graph


GRAPH = _graph()


def _reachable(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for nxt in GRAPH[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def _is_within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_no_import_cycle():
    # A package importing its own submodules (its __init__ re-exporting them)
    # is not a cycle; a submodule reaching back to itself is.
    cycles = sorted(m for m in GRAPH if m in _reachable(m))
    assert cycles == [], f"modules on an import cycle: {cycles}"


def test_simulation_imports_no_barrier_or_filter():
    sim = [m for m in GRAPH if _is_within(m, "torchcbf.sim")]
    bad = {
        m: sorted(
            t for t in GRAPH[m] if t.split(".")[1] in ("barriers", "methods", "filter")
        )
        for m in sim
    }
    assert all(not v for v in bad.values()), bad


def test_filter_imports_nothing_from_the_simulation():
    reach = _reachable("torchcbf.filter")
    assert not [m for m in reach if _is_within(m, "torchcbf.sim")]


def test_core_imports_no_application():
    core = [m for m in GRAPH if not any(_is_within(m, a) for a in APPLICATIONS)]
    bad = {
        m: sorted(t for t in GRAPH[m] if any(_is_within(t, a) for a in APPLICATIONS))
        for m in core
    }
    assert all(not v for v in bad.values()), {k: v for k, v in bad.items() if v}


def _functions():
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield name, node


def test_no_function_over_the_limit():
    long = sorted(
        (node.end_lineno - node.lineno + 1, f"{name}.{node.name}")
        for name, node in _functions()
        if node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    )
    assert long == [], f"functions over {MAX_FUNCTION_LINES} lines: {long}"


# Documents that live outside this repository (the project's private notes)
# and absolute machine paths: neither may be referred to.
OUTSIDE = re.compile(r"SPEC\s*§|SPEC\.md|facts/|\.\./shared|/work/|/home/|/Users/")
TEXT_SUFFIXES = {".py", ".md", ".toml", ".json", ".ipynb", ".cfg", ".txt", ".yml"}


def _repository_files():
    """The repository's files: git's tracked and untracked-but-not-ignored
    ones (a git-ignored venv, cache or build is not the repository's), or
    every file outside the usual build directories where there is no git."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        return [Path(line) for line in out.splitlines() if line]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "build", "dist", ".ruff_cache", ".pytest_cache"}
        return [
            p.relative_to(ROOT)
            for p in ROOT.rglob("*")
            if not any(
                part in skip or part.endswith(".egg-info")
                for part in p.relative_to(ROOT).parts
            )
        ]


def _repository_texts():
    for rel in _repository_files():
        path = ROOT / rel
        if path.is_file() and path.suffix in TEXT_SUFFIXES and path != Path(__file__):
            yield rel, path


@pytest.mark.parametrize("kind", ["documents", "paths"])
def test_no_reference_outside_the_repository(kind):
    bad = []
    for rel, path in _repository_texts():
        if path.stat().st_size > 5_000_000:
            continue
        text = path.read_text(errors="replace")
        for match in OUTSIDE.finditer(text):
            is_path = match.group(0).startswith("/")
            if is_path == (kind == "paths"):
                bad.append(f"{rel}: {match.group(0)!r}")
    assert bad == [], bad[:20]


def _package(module: str) -> str:
    """The subpackage (or top-level module) a module belongs to."""
    return ".".join(module.split(".")[:2])


def test_no_cycle_between_subpackages():
    # The layers of docs/architecture.md: a subpackage may use those below it
    # only. The top-level package's lazy names (PEP 562) are not imports.
    packages: dict[str, set[str]] = {}
    for module, targets in GRAPH.items():
        out = packages.setdefault(_package(module), set())
        out.update(_package(t) for t in targets if _package(t) != _package(module))
    packages.pop("torchcbf", None)
    for deps in packages.values():
        deps.discard("torchcbf")

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for nxt in packages.get(todo.pop(), ()):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    cycles = sorted(p for p in packages if p in reach(p))
    assert cycles == [], f"subpackages on an import cycle: {cycles}"


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def test_no_private_name_used_across_modules():
    # A module's `_name`s are its own: another module neither imports one
    # (`from torchcbf.x import _f`) nor reaches one through a module alias
    # (`x._f`). Private modules (`_validation`, `qp._common`) are shared on
    # purpose and may be imported whole.
    bad = []
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                targets = _imported(name, node, path.name == "__init__.py")
                for target, alias in zip(targets, node.names, strict=True):
                    whole_module = target.endswith("." + alias.name)
                    if _private(alias.name) and not whole_module and target in MODULES:
                        bad.append(f"{name}: from {target} import {alias.name}")
                    if whole_module:
                        aliases[alias.asname or alias.name] = target
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in MODULES and alias.asname:
                        aliases[alias.asname] = alias.name
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and _private(node.attr)
            ):
                bad.append(f"{name}: {node.value.id}.{node.attr}")
    assert bad == [], sorted(set(bad))
