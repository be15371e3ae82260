"""The documentation builds with warnings as errors, and the API pages list the public names.

Both builds write into pytest's temporary directory and nothing into the source tree.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import ttp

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


@pytest.mark.parametrize("package", ttp.SUBPACKAGES)
def test_every_subpackage_page_lists_every_public_name(html: Path, package: str) -> None:
    """Each name of ``__all__`` has its entry (an anchor) and a row in the page's tables."""
    module = importlib.import_module(f"ttp.{package}")
    page = (html / "api" / f"{package}.html").read_text(encoding="utf-8")
    missing = [name for name in module.__all__ if f'id="ttp.{package}.{name}"' not in page]
    assert not missing, f"no entry on the ttp.{package} API page: {missing}"
    unlisted = [name for name in module.__all__ if f'href="#ttp.{package}.{name}"' not in page]
    assert not unlisted, f"not in the ttp.{package} summary tables: {unlisted}"


@pytest.mark.parametrize("name", ["PoseSolver", "PoseDeformSolver", "RidgeDeformSolver"])
def test_module_pages_show_own_members_only(html: Path, name: str) -> None:
    """An nn.Module subclass documents ``forward``, none of what it inherits from torch."""
    page = (html / "api" / "solvers.html").read_text(encoding="utf-8")
    assert f'id="ttp.solvers.{name}.forward"' in page
    for inherited in ("to", "train", "register_forward_hook", "state_dict", "zero_grad"):
        assert f'id="ttp.solvers.{name}.{inherited}"' not in page, inherited


def test_build_writes_nothing_into_the_source_tree(html: Path) -> None:
    untracked = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all", "--ignored", "docs"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    ).stdout
    written = [line for line in untracked.splitlines() if "docs/_build" not in line]
    written = [line for line in written if "__pycache__" not in line and line.startswith("!!")]
    assert not written, f"the docs build wrote into the source tree: {written}"
