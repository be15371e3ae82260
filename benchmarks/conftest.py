"""pytest configuration for the benchmarks (pytest-benchmark).

- collects ``bench_*.py`` under ``benchmarks/`` (the default ``python_files`` is ``test_*.py``,
  and a ``benchmarks/pytest.ini`` would move the rootdir), so ``pytest benchmarks`` runs them;
- puts ``tests/`` on ``sys.path`` so the benchmarks reuse the tests' input builders
  (``from builders import ...``);
- records the git commit, the torch version and ``torch.get_num_threads()`` (and the peers'
  versions) in pytest-benchmark's ``machine_info``/``commit_info``, so they land in the JSON;
- ``TTP_BENCH_SMOKE=1`` shrinks every size by 100x (10^5 -> 10^3) for a CI smoke run with
  ``--benchmark-disable``; the JSON then says ``"smoke": true``.
"""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
TESTS_DIR = ROOT / "tests"

if str(TESTS_DIR) not in sys.path:
    sys.path.insert(0, str(TESTS_DIR))

#: factor by which TTP_BENCH_SMOKE=1 divides every benchmark size
SMOKE_DIVISOR = 100
PEERS = ("kornia", "theseus-ai", "scipy", "numpy", "pytest-benchmark")


def smoke_mode() -> bool:
    """True when TTP_BENCH_SMOKE is set to a non-empty value other than 0."""
    return os.environ.get("TTP_BENCH_SMOKE", "0") not in ("", "0")


def pytest_configure(config: pytest.Config) -> None:
    # --benchmark-json results/x.json fails if results/ (gitignored) does not exist yet.
    json_path = config.getoption("benchmark_json", default=None)
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Module | None:
    """Collect ``benchmarks/**/bench_*.py`` as test modules.

    Paths named on the command line are already collected by pytest's python plugin, so they are
    skipped here to avoid collecting a module twice.
    """
    if file_path.suffix != ".py" or not file_path.name.startswith("bench_"):
        return None
    if BENCH_DIR not in file_path.resolve().parents or parent.session.isinitpath(file_path):
        return None
    ihook = parent.session.gethookproxy(file_path)
    return ihook.pytest_pycollect_makemodule(module_path=file_path, parent=parent)


def _git(*args: str) -> str | None:
    try:
        result = subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip()


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def pytest_benchmark_update_machine_info(config: pytest.Config, machine_info: dict) -> None:
    status = _git("status", "--porcelain", "--untracked-files=no")
    machine_info["ttp_commit"] = _git("rev-parse", "HEAD")
    machine_info["ttp_dirty"] = None if status is None else bool(status)
    machine_info["torch_version"] = torch.__version__
    machine_info["torch_num_threads"] = torch.get_num_threads()
    machine_info["torch_num_interop_threads"] = torch.get_num_interop_threads()
    machine_info["peer_versions"] = {name: _version(name) for name in PEERS}
    machine_info["smoke"] = smoke_mode()


def pytest_benchmark_update_commit_info(config: pytest.Config, commit_info: dict) -> None:
    # pytest-benchmark fills id/dirty from `git describe`; keep the full hash and torch next to it.
    commit_info.setdefault("id", _git("rev-parse", "HEAD"))
    commit_info["torch_version"] = torch.__version__
    commit_info["torch_num_threads"] = torch.get_num_threads()


@pytest.fixture(scope="session")
def bench_size() -> Callable[[int], int]:
    """``bench_size(n)``: ``n``, or ``n // 100`` (at least 1) when TTP_BENCH_SMOKE=1."""
    divisor = SMOKE_DIVISOR if smoke_mode() else 1

    def size(n: int) -> int:
        return max(1, n // divisor)

    return size
