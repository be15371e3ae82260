"""Shared fixtures: dtypes, per-dtype tolerances, the hypothesis CI profile, shared data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from builders import shared_data_dir
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    max_examples=40,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", max_examples=300, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config: pytest.Config) -> None:
    # The tests run many tiny ops, for which intra-op threads cost more than they give, and on
    # a loaded 2-core machine they oversubscribe it (5-20x slower); TTP_TEST_THREADS overrides.
    torch.set_num_threads(int(os.environ.get("TTP_TEST_THREADS", "1")))


#: absolute/relative tolerances by dtype, for values that should agree to rounding
TOLERANCES = {
    torch.float32: {"atol": 1e-5, "rtol": 1e-5},
    torch.float64: {"atol": 1e-12, "rtol": 1e-10},
}

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request: pytest.FixtureRequest) -> torch.dtype:
    return request.param


@pytest.fixture
def tol(dtype: torch.dtype) -> dict[str, float]:
    return TOLERANCES[dtype]


@pytest.fixture
def device() -> torch.device:
    """The device under test: TTP_TEST_DEVICE (default cpu)."""
    return torch.device(os.environ.get("TTP_TEST_DEVICE", "cpu"))


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(0)


@pytest.fixture
def shared_data() -> Path:
    """../shared/data (or TTP_SHARED_DATA); tests that need it skip with a reason if absent."""
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"shared data not found at {path} (set TTP_SHARED_DATA)")
    return path
