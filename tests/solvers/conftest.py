"""Fixtures of the solver tests."""

from __future__ import annotations

import importlib
import importlib.util

import pytest

THESEUS_BACKEND = "ttp.solvers.theseus_backend"


@pytest.fixture
def theseus_backend() -> str:
    """``"theseus"``, once ``ttp.solvers.theseus_backend`` exists: the tests that take this
    fixture skip until the module lands and run from then on. Only its absence skips; a module
    that exists but fails to import fails the test."""
    if importlib.util.find_spec(THESEUS_BACKEND) is None:
        pytest.skip(f"{THESEUS_BACKEND} does not exist yet")
    importlib.import_module(THESEUS_BACKEND)
    return "theseus"
