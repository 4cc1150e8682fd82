"""The package rules of docs/design.md ("What may import what"), checked on the source: every
`import` statement (module level or inside a function) of every file of a package."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cache_schemas", "runtime", "teacher", "pipeline", "diagnostics", "libero_sim", "trainer", "serving", "evaluation", "experiment")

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
