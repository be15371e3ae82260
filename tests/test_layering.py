"""The import layering of docs/architecture.rst, checked on the source (imports point down only)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ttp"

#: which ttp subpackages each subpackage may import (besides itself)
ALLOWED = {
    "geometry": set(),
    "solvers": {"geometry"},
    "render": {"geometry"},
    "losses": {"geometry", "solvers", "render"},
    "metrics": {"geometry", "solvers", "render"},
    "data": {"geometry", "solvers", "render", "losses", "metrics"},
    "nrsfm": {"geometry", "solvers"},
    "models": {"geometry", "solvers", "render", "losses", "metrics", "data", "nrsfm"},
}
#: modules at the package root that every layer may import (they import no layer)
SHARED = {"_optional", "_io"}
#: third-party engines confined to one module
CONFINED = {"theseus": "ttp/solvers/theseus_backend.py"}


def _imports(path: Path) -> list[tuple[str, int]]:
    """Absolute module names imported by a file (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    package = parts[:-1]  # the package a module (or an __init__) resolves "." against
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ((node.module,) if node.module else ()))
            else:
                name = node.module or ""
            found.append((name, node.lineno))
    return found


def _sources() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


@pytest.mark.parametrize("subpackage", sorted(ALLOWED))
def test_subpackage_exists(subpackage: str) -> None:
    assert (PACKAGE / subpackage / "__init__.py").is_file()


def test_imports_point_down() -> None:
    violations = []
    for path in _sources():
        rel = path.relative_to(PACKAGE)
        if len(rel.parts) < 2:
            continue
        own = rel.parts[0]
        for name, line in _imports(path):
            parts = name.split(".")
            if parts[0] != "ttp" or len(parts) < 2 or parts[1] in {own, *SHARED}:
                continue
            if parts[1] not in ALLOWED[own]:
                violations.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {name}")
    assert not violations, "layering violations:\n" + "\n".join(violations)


def test_engines_confined_to_their_adapter() -> None:
    violations = []
    for path in _sources():
        rel = str(path.relative_to(PACKAGE.parent))
        for name, line in _imports(path):
            top = name.split(".")[0]
            if top in CONFINED and rel != CONFINED[top]:
                violations.append(f"{rel}:{line} imports {name} (only {CONFINED[top]} may)")
    assert not violations, "\n".join(violations)


def test_import_resolver_sees_relative_imports() -> None:
    # Guard the checker itself: geometry/camera.py imports .conversions relatively.
    names = {n for n, _ in _imports(PACKAGE / "geometry" / "camera.py")}
    assert "ttp.geometry.conversions" in names


@pytest.mark.parametrize("subpackage", ["geometry", "solvers", "render"])
def test_low_layers_import_alone(subpackage: str) -> None:
    """Importing a low layer loads no higher ttp layer and no heavy optional engine."""
    code = (
        f"import sys, importlib; importlib.import_module('ttp.{subpackage}');"
        "bad = sorted(m for m in sys.modules if m.startswith('ttp.') and "
        f"m.split('.')[1] not in {sorted(ALLOWED[subpackage] | {subpackage} | SHARED)!r});"
        "heavy = sorted(m for m in ('theseus', 'trimesh', 'kornia', 'cv2') if m in sys.modules);"
        "print(bad, heavy); raise SystemExit(1 if bad or heavy else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
