"""Every import of the shipped code is declared: the standard library, the package itself, or a dependency in
pyproject.toml (the test suite's own imports: a dependency or the ``test`` extra). A fresh machine has nothing
else, so an undeclared import passes here only where someone installed it by hand; this test fails instead."""

import ast
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
OWN = {"agpnet_taichi", "kernels", "policies", "tests"}
# Import names whose distribution is not installed here cannot be looked up; these are the project's own.
KNOWN = {"cv2": "opencv-python-headless", "serial": "pyserial", "PIL": "pillow", "yaml": "pyyaml"}


def _names(requirements) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in requirements}


def _imports(root: Path) -> dict[str, str]:
    """Top-level module name -> one file importing it, over every import statement (function-level too)."""
    found: dict[str, str] = {}
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split(".")[0], str(path.relative_to(ROOT)))
    return found


def _undeclared(roots, declared: set[str]) -> list[str]:
    dists = md.packages_distributions()
    missing = []
    for root in roots:
        for top, where in _imports(ROOT / root).items():
            if top in sys.stdlib_module_names or top in OWN:
                continue
            candidates = {d.lower().replace("_", "-") for d in dists.get(top, [KNOWN.get(top, top)])}
            if not candidates & declared:
                missing.append(f"{top} (imported in {where}; distributions {sorted(candidates)})")
    return sorted(missing)


OPTIONAL = _names(PROJECT["optional-dependencies"]["distributed"])
"""The extra that library code may import, lazily (inside functions): the package works without it."""


def test_library_imports_are_declared_dependencies():
    assert _undeclared(("agpnet_taichi", "kernels", "policies"), _names(PROJECT["dependencies"]) | OPTIONAL) == []


def test_the_optional_extra_is_imported_only_inside_functions():
    """``import agpnet_taichi`` and every command work without Ray: no module imports it at its top level."""
    top_level = []
    for root in ("agpnet_taichi", "kernels", "policies"):
        for path in sorted((ROOT / root).rglob("*.py")):
            for node in ast.parse(path.read_text(), str(path)).body:
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
                top_level += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in OPTIONAL]
    assert top_level == []


def test_test_imports_are_declared():
    declared = _names(PROJECT["dependencies"]) | _names(PROJECT["optional-dependencies"]["test"]) | OPTIONAL
    assert _undeclared(("tests",), declared) == []


def test_benchmark_imports_are_declared():
    declared = _names(PROJECT["dependencies"]) | _names(PROJECT["optional-dependencies"]["bench"]) | OPTIONAL
    assert _undeclared(("scripts",), declared) == []


def test_an_undeclared_import_is_caught(tmp_path, monkeypatch):
    """The check itself: a module importing scipy, against a declaration list without it."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "m.py").write_text("import numpy\n\ndef f():\n    from scipy.spatial import cKDTree\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert [m.split(" ")[0] for m in _undeclared(("pkg",), {"numpy"})] == ["scipy"]
    assert _undeclared(("pkg",), {"numpy", "scipy"}) == []


@pytest.mark.parametrize("name", sorted(_names(PROJECT["dependencies"])))
def test_every_declared_dependency_is_pinned(name):
    pins = _names(line for line in (ROOT / "constraints.txt").read_text().splitlines()
                  if line.strip() and not line.startswith("#"))
    assert name in pins, f"{name} is a dependency without a tested pin in constraints.txt"


def test_no_module_imports_another_modules_underscore_name():
    """Modules share only public names: JSON conversion (``io.jsonable``), the progress bar
    (``progress.ProgressBar``), the Agg figure (``io.agg_figure``), config rebuilding
    (``io.config_from_dict``) and the rest. Function-level imports count too."""
    borrowed = []
    for root in ("agpnet_taichi", "policies", "kernels"):
        for path in sorted(Path(ROOT, root).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.ImportFrom):
                    borrowed += [f"{path.relative_to(ROOT)}:{node.lineno}: {a.name}" for a in node.names
                                 if a.name.startswith("_") and not a.name.startswith("__")]
    assert borrowed == []


def test_the_wheel_lists_every_subpackage():
    """A non-editable ``pip install .`` installs only the packages pyproject.toml lists: each folder of the package
    with an ``__init__.py`` must be one of them, under its installed name."""
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = {Path(d): name for name, d in tool["package-dir"].items()}
    found = set()
    for folder, name in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    assert found - set(tool["packages"]) == set()
