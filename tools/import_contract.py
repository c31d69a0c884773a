"""The import contract: data flows one way, ``core`` ← ``kinematic`` ← ``data`` ← ``learned`` ← ``scheduler`` ← face.

Run by ``make lint`` (and so by ``make test`` and CI). Every ``import`` and ``from ... import`` of every module is
read from the source (imports inside functions and ``TYPE_CHECKING`` blocks included), and the build fails when a
module imports:

- a safefilter module of a higher layer (an *upward* import);
- the face package ``safefilter`` itself from below the face (its ``__init__`` is the public API, not a library);
- an external package its layer must not load (torch in the scheduler, any heavy engine in ``core``).

Module names come from ``[tool.setuptools] package-dir`` in ``pyproject.toml``, so the folders ``kinematic/`` and
friends map to ``safefilter.kinematic`` exactly as the install maps them. import-linter cannot be used: its graph
builder walks the root package's folder, and these sub-packages live in sibling folders.

Usage: ``python tools/import_contract.py [REPO]``; exits 1 and prints one line per violation.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

import tomllib

#: Layers from the bottom up; a module may import its own layer and the ones below it. The face is everything else.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", ("safefilter.core", "safefilter.io", "safefilter.paths")),
    ("kinematic", ("safefilter.kinematic",)),
    ("data", ("safefilter.data",)),
    ("learned", ("safefilter.learned",)),
    ("scheduler", ("safefilter.scheduler",)),
)
FACE = "face"
#: External packages a layer must never import (the prefix matches sub-modules too).
FORBIDDEN_EXTERNAL: dict[str, tuple[str, ...]] = {
    "core": ("pinocchio", "coal", "torch", "pybullet", "h5py", "osqp", "safetensors", "matplotlib"),
    "kinematic": ("torch", "h5py", "matplotlib"),
    "data": ("matplotlib",),
    "learned": ("matplotlib",),
    "scheduler": ("torch", "safetensors", "pybullet", "h5py", "matplotlib"),
}
#: Modules exempt from an external rule, with the reason (cross-check references load a second engine on purpose).
EXTERNAL_EXEMPT: dict[str, str] = {}


@dataclass(frozen=True)
class Violation:
    path: str
    line: int
    module: str
    imported: str
    why: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.module} imports {self.imported}: {self.why}"


def layer_of(module: str) -> str:
    for name, prefixes in LAYERS:
        if any(module == prefix or module.startswith(prefix + ".") for prefix in prefixes):
            return name
    return FACE


def _rank(layer: str) -> int:
    names = [name for name, _ in LAYERS]
    return names.index(layer) if layer in names else len(names)


def package_dirs(repo: Path) -> dict[str, str]:
    """Folder (relative to the repository) → package name, from ``pyproject.toml``."""
    config = tomllib.loads((repo / "pyproject.toml").read_text())
    return {folder: package for package, folder in config["tool"]["setuptools"]["package-dir"].items()}


def module_files(repo: Path) -> dict[str, Path]:
    """Every installed module's dotted name → its source file."""
    folders = package_dirs(repo)
    modules: dict[str, Path] = {}
    for folder, package in folders.items():
        for path in sorted((repo / folder).glob("*.py")):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            modules[name] = path
    return modules


def _imported(node: ast.AST, module: str, is_package: bool) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom):
        if node.level:  # relative: resolve against this module's package
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[: len(base) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        # ``from safefilter import core`` imports the module safefilter.core, not the face's namespace.
        return [f"{target}.{alias.name}" for alias in node.names] + [target]
    return []


def check_source(module: str, source: str, path: str, known: set[str], is_package: bool = False) -> list[Violation]:
    """The contract's violations in one module's source."""
    layer = layer_of(module)
    found: list[Violation] = []
    for node in ast.walk(ast.parse(source, filename=path)):
        names = _imported(node, module, is_package)
        if not names:
            continue
        line = getattr(node, "lineno", 0)
        if isinstance(node, ast.ImportFrom):
            # keep the most specific name that is a module: `from a.b import c` is a.b.c when c is a module
            target, members = names[-1], names[:-1]
            names = [name for name in members if name in known] or [target]
        for name in names:
            if name == "safefilter" or name.startswith("safefilter."):
                if layer != FACE and name == "safefilter":
                    found.append(Violation(path, line, module, name, "only the face may import the face package"))
                    continue
                target_layer = layer_of(name)
                if _rank(target_layer) > _rank(layer):
                    found.append(
                        Violation(path, line, module, name, f"upward import ({layer} must not import {target_layer})")
                    )
            elif module not in EXTERNAL_EXEMPT:
                top = name.split(".")[0]
                if top in FORBIDDEN_EXTERNAL.get(layer, ()):
                    found.append(Violation(path, line, module, name, f"the {layer} layer must not import {top}"))
    return found


def check_repo(repo: Path) -> list[Violation]:
    modules = module_files(repo)
    known = set(modules)
    found: list[Violation] = []
    for module, path in modules.items():
        found += check_source(
            module, path.read_text(), str(path.relative_to(repo)), known, is_package=path.stem == "__init__"
        )
    return found


def main(argv: list[str]) -> int:
    repo = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parents[1]
    found = check_repo(repo)
    for violation in found:
        print(violation)
    modules = len(module_files(repo))
    print(f"import contract: {modules} modules, {len(found)} violation{'s' * (len(found) != 1)}")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
