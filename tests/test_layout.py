"""The package rules of docs/design.md ("What may import what"), checked on the source: every
`import` statement (module level or inside a function) of every file of a package."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = (
    "cache_schemas",
    "runtime",
    "teacher",
    "pipeline",
    "diagnostics",
    "libero_sim",
    "trainer",
    "serving",
    "evaluation",
    "experiment",
)

# package -> the project packages it may import (itself always allowed).
ALLOWED: dict[str, set[str]] = {
    "cache_schemas": set(),
    "runtime": set(),
    "teacher": {"cache_schemas"},
    "diagnostics": {"cache_schemas"},
    "libero_sim": {"cache_schemas", "runtime"},
    "pipeline": {"cache_schemas", "runtime", "teacher", "diagnostics", "libero_sim"},
    "trainer": {"cache_schemas", "runtime"},
    "serving": {"cache_schemas"},
    "evaluation": {"cache_schemas", "runtime", "libero_sim", "serving"},
    # The top floor (`g3vla-experiment`): every other package's functions; nothing imports it.
    "experiment": {"cache_schemas", "runtime", "teacher", "pipeline", "diagnostics", "libero_sim", "trainer", "serving", "evaluation"},
}
# The one place where a policy is chosen: `g3vla-serve` loads a trained run or the scripted policy.
FILE_EXCEPTIONS: dict[str, set[str]] = {"serving/cli.py": {"trainer", "libero_sim"}}
# Nothing may import the command that chooses a policy, or the trainer through it.
FORBIDDEN_MODULES = {"serving.cli"}


def imported_modules(path: Path, root: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the file's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                found.add(".".join([*base, node.module] if node.module else base))
            elif node.module:
                found.add(node.module)
    return found


def violations(root: Path = ROOT) -> list[str]:
    out = []
    for package in PACKAGES:
        folder = root / package
        if not folder.is_dir():
            continue
        for path in sorted(folder.rglob("*.py")):
            rel = str(path.relative_to(root))
            allowed = ALLOWED[package] | FILE_EXCEPTIONS.get(rel, set()) | {package}
            for module in sorted(imported_modules(path, root)):
                top = module.split(".")[0]
                if top in PACKAGES and top not in allowed:
                    out.append(f"{rel} imports {module}")
                if module in FORBIDDEN_MODULES and rel not in FILE_EXCEPTIONS:
                    out.append(f"{rel} imports {module}")
    return out


def test_packages_import_only_what_the_design_allows():
    assert violations() == []


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_only(tree: ast.Module) -> set[ast.AST]:
    """The import statements under `if TYPE_CHECKING:`: read by type checkers, never run."""
    found: set[ast.AST] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            found.update(n for stmt in node.body for n in ast.walk(stmt) if isinstance(n, ast.Import | ast.ImportFrom))
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the product's modules it imports when it runs (at module level or inside a
    function; not the type checker's `if TYPE_CHECKING:` imports). `from package import name`
    counts as importing the submodule `package.name` where there is one, else the package."""
    modules = {
        module_name(path, root): path for package in PACKAGES if (root / package).is_dir() for path in (root / package).rglob("*.py")
    }
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges: set[str] = set()
        type_only = _type_only(tree)
        for node in ast.walk(tree):
            if node in type_only:
                continue
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                source = ".".join([*base, node.module] if node.module else base)
                targets = [f"{source}.{alias.name}" if f"{source}.{alias.name}" in modules else source for alias in node.names]
            else:
                continue
            edges.update(t for t in targets if t in modules and t != name)
        graph[name] = edges
    return graph


def import_cycles(root: Path = ROOT) -> list[list[str]]:
    """Every strongly connected group of more than one module (Tarjan's algorithm), each sorted."""
    graph, index, low, stack, on_stack, cycles = import_graph(root), {}, {}, [], set(), []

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
            group = []
            while not group or group[-1] != v:
                group.append(stack.pop())
                on_stack.discard(group[-1])
            if len(group) > 1:
                cycles.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(cycles)


def test_no_module_imports_itself_through_others():
    """No import cycle between the product's modules: a module is built on the ones below it."""
    assert import_cycles() == []


def test_checker_sees_an_import_cycle(tmp_path):
    """The cycle checker itself: the executors' base importing one of its own subclasses (inside a
    function, as a registry would) is a cycle; so is one through a package's `__init__`."""
    shutil.copytree(ROOT / "pipeline", tmp_path / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    assert import_cycles(tmp_path) == []
    base = tmp_path / "pipeline" / "executors" / "base.py"
    base.write_text(base.read_text() + "\n\ndef planted():\n    from pipeline.executors.local import LocalExecutor\n")
    assert import_cycles(tmp_path) == [["pipeline.executors.base", "pipeline.executors.local"]]
    base.write_text(base.read_text() + "\n\nfrom pipeline.executors import make_executor\n")
    assert any({"pipeline.executors", "pipeline.executors.base"} <= set(cycle) for cycle in import_cycles(tmp_path))


@pytest.mark.parametrize("package", [p for p in PACKAGES if (ROOT / p).is_dir() and set(PACKAGES) - ALLOWED[p] - {p}])
def test_checker_sees_a_forbidden_import(tmp_path, package):
    """The checker itself: a forbidden import planted in a copy of each package is reported, both
    as `import` inside a function and as a relative `from` import."""
    forbidden = next(p for p in PACKAGES if p not in ALLOWED[package] and p != package)
    shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    assert violations(tmp_path) == []
    (tmp_path / package / "planted.py").write_text(f"def f():\n    import {forbidden}.x\n")
    (tmp_path / package / "planted_rel.py").write_text(f"from ..{forbidden} import y\n")
    found = violations(tmp_path)
    assert f"{package}/planted.py imports {forbidden}.x" in found
    assert f"{package}/planted_rel.py imports {forbidden}" in found


@pytest.mark.parametrize("package", [p for p in PACKAGES if p != "experiment" and (ROOT / p).is_dir()])
def test_nothing_imports_the_experiment_package(tmp_path, package):
    """`experiment` may import every package, and no package may import it."""
    assert ALLOWED["experiment"] == set(PACKAGES) - {"experiment"}
    shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / package / "planted.py").write_text("from experiment.plan import plan_experiment\n")
    assert violations(tmp_path) == [f"{package}/planted.py imports experiment.plan"]


def test_importing_the_simulator_package_writes_no_file(tmp_path):
    """libero_sim's modules set renderer variables on import but write nothing (LIBERO's config is
    written on first use of the simulator)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "HOME": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    code = "import " + ", ".join(f"libero_sim.{p.stem}" for p in sorted((ROOT / "libero_sim").glob("*.py")) if p.stem != "__init__")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True)
    assert [p for p in tmp_path.rglob("*")] == []
