"""The documentation builds with warnings as errors, and the API pages list the public names.

Both builds write into pytest's temporary directory (the autosummary stubs still go to
``docs/api/generated/``, which is gitignored).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import ttp.geometry
import ttp.solvers

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _sphinx(builder: str, out: Path, doctrees: Path) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q"]
    command += ["-b", builder, "-d", str(doctrees), str(DOCS), str(out)]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)


def _check(result: subprocess.CompletedProcess[str]) -> None:
    if result.returncode != 0:
        print(result.stdout)
        print(result.stderr, file=sys.stderr)
    assert result.returncode == 0, f"sphinx failed:\n{result.stderr}"


@pytest.fixture(scope="module")
def html(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the HTML docs once for this module; the output directory."""
    tmp = tmp_path_factory.mktemp("docs")
    out = tmp / "html"
    _check(_sphinx("html", out, tmp / "doctrees"))
    return out


def test_html_build_has_no_warnings(html: Path) -> None:
    assert (html / "index.html").is_file()
    assert (html / "conventions.html").is_file()
    assert (html / "solvers.html").is_file()


def test_narrative_examples_run(tmp_path: Path) -> None:
    _check(_sphinx("doctest", tmp_path / "doctest", tmp_path / "doctrees"))


def test_geometry_page_lists_every_public_name(html: Path) -> None:
    page = (html / "api" / "generated" / "ttp.geometry.html").read_text(encoding="utf-8")
    missing = [
        name for name in ttp.geometry.__all__ if f'href="ttp.geometry.{name}.html' not in page
    ]
    assert not missing, f"not on the ttp.geometry API page: {missing}"
    for name in ttp.geometry.__all__:
        assert (html / "api" / "generated" / f"ttp.geometry.{name}.html").is_file(), name


def test_solvers_page_lists_every_public_name(html: Path) -> None:
    page = (html / "api" / "generated" / "ttp.solvers.html").read_text(encoding="utf-8")
    missing = [name for name in ttp.solvers.__all__ if f'href="ttp.solvers.{name}.html' not in page]
    assert not missing, f"not on the ttp.solvers API page: {missing}"


@pytest.mark.parametrize("name", ["PoseSolver", "PoseDeformSolver", "RidgeDeformSolver"])
def test_module_pages_show_own_members_only(html: Path, name: str) -> None:
    """An nn.Module subclass documents ``forward``, none of what it inherits from torch."""
    page = (html / "api" / "generated" / f"ttp.solvers.{name}.html").read_text(encoding="utf-8")
    assert f'id="ttp.solvers.{name}.forward"' in page
    for inherited in ("to", "train", "register_forward_hook", "state_dict", "zero_grad"):
        assert f'id="ttp.solvers.{name}.{inherited}"' not in page, inherited


@pytest.mark.parametrize("package", ttp.SUBPACKAGES)
def test_every_subpackage_has_a_page(html: Path, package: str) -> None:
    assert (html / "api" / "generated" / f"ttp.{package}.html").is_file()
