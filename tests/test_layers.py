"""The layers (docs/architecture.md) import one way: kernels <- sim <- env <- policies <- experiments <- cli, with
hardware on sim and env, and the shared seams (``io``, ``progress``, the package's version) open to all. Every
import statement counts, module level and function level alike (walked with ``ast``). No module imports another
module's underscore name, and every function-level import says why it is not at the module's top."""

import ast
import io
import tokenize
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
    "shared": ("io", "progress", "ray_cluster", "checks", "__version__"),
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



def _library() -> list[Path]:
    """The library's source files (tests/ and scripts/ are not walked)."""
    return [path for root in ("agpnet_taichi", "kernels", "policies") for path in sorted((ROOT / root).rglob("*.py"))]


def _private_owner(target: str) -> str | None:
    """The module owning the first underscore part of the dotted ``target``, under the installed names (dunders
    such as ``__version__`` are public), or None where no part is private."""
    parts = target.split(".")
    if parts[0] in ("kernels", "policies"):
        parts = ["agpnet_taichi", *parts]
    for i, part in enumerate(parts):
        if part.startswith("_") and not (part.startswith("__") and part.endswith("__")):
            return ".".join(parts[:i])
    return None


def test_no_module_imports_another_modules_underscore_name():
    """``from agpnet_taichi.x import _y``, ``from .x import _y`` and ``import agpnet_taichi.x._y`` count, module level
    and function level; a module may import its own underscore names, a package its private submodules."""
    borrowed = []
    for path in _library():
        mine = _module(path)
        for target in _imported(path):
            owner = _private_owner(target) if layer(target) is not None else None
            if owner is not None and mine != owner and not mine.startswith(owner + "."):
                borrowed.append(f"{path.relative_to(ROOT)}: {target}")
    assert borrowed == []


def _own_nodes(scope):
    """The nodes of a function's or class's body, without those of the functions and classes nested in it."""
    stack = list(scope.body)
    while stack:
        node = stack.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            stack.extend(ast.iter_child_nodes(node))


def _unexplained(path: Path) -> list[str]:
    """The functions (and classes) of ``path`` that import in their body with no comment on the lines of their first
    import statement or on the two lines above it. The comment says why those imports are not at the module's top:
    torch, cv2, matplotlib, tensorboard, pyserial or the optional Ray loaded on first use, the cli's pattern (no
    command code at a cli module's top), an import cycle."""
    text = path.read_text()
    comments = {tok.start[0] for tok in tokenize.generate_tokens(io.StringIO(text).readline)
                if tok.type == tokenize.COMMENT}
    found = []
    for scope in ast.walk(ast.parse(text, str(path))):
        if isinstance(scope, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            imports = [n for n in _own_nodes(scope) if isinstance(n, (ast.Import, ast.ImportFrom))]
            first = min(imports, key=lambda n: n.lineno, default=None)
            if first is not None and not comments & set(range(first.lineno - 2, first.end_lineno + 1)):
                found.append(f"{path.relative_to(ROOT)}:{first.lineno} ({scope.name})")
    return found


def test_every_function_level_import_says_why():
    """Imports belong at a module's top (docs/architecture.md); a function that imports in its body, on purpose,
    says why in a comment by its first import statement."""
    assert [f for path in _library() for f in _unexplained(path)] == []
