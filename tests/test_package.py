"""Packaging habits: one source for the version, ``python -m ttp``, the typed marker, the
licence the metadata declares, a changelog entry for the version, an ``__all__``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import ttp

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]


def test_version_has_one_source() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert ttp.__version__ in (ROOT / "CHANGELOG.md").read_text()


def test_python_m_ttp() -> None:
    run = [sys.executable, "-m", "ttp"]
    version = subprocess.run([*run, "--version"], capture_output=True, text=True, check=True)
    assert version.stdout.strip() == f"ttp {ttp.__version__}"
    info = subprocess.run([*run, "--info"], capture_output=True, text=True, check=True).stdout
    assert "torch " in info and "ttp[theseus]" in info


def test_typed_and_licensed() -> None:
    assert (ROOT / "ttp" / "py.typed").is_file()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == {"text": "MIT"}
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


def test_top_level_all() -> None:
    assert set(ttp.__all__) == {"SUBPACKAGES", "__version__"}
    assert all(hasattr(ttp, name) for name in ttp.__all__)
