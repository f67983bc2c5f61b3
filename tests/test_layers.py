"""The layers (docs/architecture.md) import one way: kernels <- sim <- env <- policies <- experiments <- cli, with
hardware on sim and env, and the shared seams (``io``, ``progress``, the package's version) open to all. Every
import statement counts, module level and function level alike (walked with ``ast``)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RANK = {"kernels": 0, "sim": 1, "env": 2, "hardware": 3, "policies": 3, "experiments": 4, "cli": 5}
"""A module may import its own layer and those ranked lower; hardware and policies rank alike and do not import
each other."""
LAYERS = {
    "sim": ("sim",),
    "env": ("env",),
    "experiments": ("experiments",),
    "hardware": ("hardware",),
    "cli": ("cli",),
    "shared": ("io", "progress", "ray_cluster", "__version__"),
}
KNOWN_BREAKS: dict[tuple[str, str], str] = {}
"""Upward imports allowed for now, each (layer, module) with the reason: none are left."""


def layer(module: str) -> str | None:
    """The layer of a dotted module name of this project, or None for another package."""
    parts = module.split(".")
    if parts[0] in ("kernels", "policies"):  # the source folders, installed as agpnet_taichi.kernels / .policies
        parts = ["agpnet_taichi", *parts]
    if parts[0] != "agpnet_taichi":
        return None
    if len(parts) == 1:
        return "api"
    if parts[1] in ("kernels", "policies"):
        return parts[1]
    for name, modules in LAYERS.items():
        if parts[1] in modules:
            return name
    return "api"  # a name the package's root exports (agpnet_taichi.SimConfig): the top, as the cli


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] != "agpnet_taichi":
        parts.insert(0, "agpnet_taichi")
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(path: Path) -> list[str]:
    """The modules (and ``module.name`` for each name of a ``from`` import) that the file imports."""
    here = _module(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1] if node.level else [])
            module = ".".join(p for p in (base, node.module or "") if p)
            out += [f"{module}.{a.name}" for a in node.names]  # the names: a package's root is no dependency
    return out


def _breaks() -> dict[tuple[str, str], list[str]]:
    found: dict[tuple[str, str], list[str]] = {}
    for root in ("agpnet_taichi", "kernels", "policies"):
        for path in sorted((ROOT / root).rglob("*.py")):
            mine = layer(_module(path))
            for target in _imported(path):
                theirs = layer(target)
                if theirs is None or theirs == mine or "shared" in (mine, theirs) or mine == "api":
                    continue
                if (theirs == "api" and mine != "cli") or RANK.get(theirs, 0) > RANK[mine] or {mine, theirs} == {"hardware", "policies"}:
                    key = (mine, ".".join(target.split(".")[:2]))
                    found.setdefault(key, []).append(f"{path.relative_to(ROOT)}: {target}")
    return found


def test_imports_run_down_the_layers():
    found = _breaks()
    unexpected = {k: v for k, v in found.items() if k not in KNOWN_BREAKS}
    assert unexpected == {}, "upward imports (layer, module): " + repr(unexpected)


def test_every_known_break_still_exists():
    """A break that is gone comes off the list, so that the list says what is left."""
    assert sorted(set(KNOWN_BREAKS) - set(_breaks())) == []


def test_every_module_has_a_layer():
    """A new module is placed in LAYERS (else it would pass for the package's root)."""
    for root in ("agpnet_taichi", "kernels", "policies"):
        for path in sorted((ROOT / root).rglob("*.py")):
            module = _module(path)
            assert module == "agpnet_taichi" or layer(module) != "api", f"{module} has no layer: add it to LAYERS"
