"""The package's layering (docs/design.md, "Module map"): each subpackage imports only
the subpackages below it, no module imports a private name from another subpackage,
and tests and benchmarks import only public names.

Read from the source with `ast` (nothing is imported), so a violation names the file and
line. The guard against a trivially passing test: the walk must find every layer and at
least one import between two of them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "shfit"

#: Bottom to top; a subpackage may import any layer at or below its own index.
LAYERS = ("_internal", "core", "io", "scene", "transport", "fields", "render", "sampling",
          "inverse", "interop", "app")


def _imports(path: Path):
    """(line, imported module, names) for every absolute `shfit` import in `path`."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "shfit" or node.module.startswith("shfit."):
                yield node.lineno, node.module, [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level:
            yield node.lineno, _resolve(path, node), [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "shfit" or a.name.startswith("shfit."):
                    yield node.lineno, a.name, []


def _resolve(path: Path, node: ast.ImportFrom) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    base = parts[: len(parts) - node.level + (1 if path.name == "__init__.py" else 0)]
    return ".".join(base + ([node.module] if node.module else []))


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "shfit" else None


def _package_files():
    return sorted(p for p in PKG.rglob("*.py") if p.parent != PKG)


def test_every_layer_exists():
    found = {p.relative_to(PKG).parts[0] for p in _package_files()}
    assert set(LAYERS) <= found, f"missing layers: {set(LAYERS) - found}"
    assert found <= set(LAYERS), f"subpackages not in the layer table: {found - set(LAYERS)}"


def test_imports_run_downwards():
    bad, seen = [], 0
    for path in _package_files():
        own = path.relative_to(PKG).parts[0]
        for line, module, _ in _imports(path):
            other = _layer(module)
            if other is None or other == own:
                continue
            seen += 1
            if other not in LAYERS or LAYERS.index(other) > LAYERS.index(own):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {own} imports {module}")
    assert seen > 20, "the walk found almost no cross-layer imports: it cannot be checking"
    assert not bad, "imports that run upwards:\n" + "\n".join(bad)


def _private(module: str, names: list[str]) -> list[str]:
    out = [n for n in names if n.startswith("_") and not n.startswith("__")]
    if any(p.startswith("_") and p not in ("_internal", "__init__")
           for p in module.split(".")[1:]):
        out.append(module)
    return out


def test_no_private_names_across_subpackages():
    bad = []
    for path in _package_files():
        own = path.relative_to(PKG).parts[0]
        for line, module, names in _imports(path):
            if _layer(module) in (own, None):
                continue
            for name in _private(module, names):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name} from {module}")
    assert not bad, "private names imported across subpackages:\n" + "\n".join(bad)


@pytest.mark.parametrize("folder", ["tests", "experiments"])
def test_tests_and_benchmarks_import_public_names(folder):
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for line, module, names in _imports(path):
            if not module.startswith("shfit"):
                continue
            for name in _private(module, names):
                if name.startswith("shfit._internal"):
                    name = module  # the private package itself is off limits here
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name} from {module}")
    assert not bad, f"{folder}/ imports private names:\n" + "\n".join(bad)
