"""Helpers shared by the SO(3) and the conversion tests: float64 references, tolerant
comparisons, hard-angle inputs at the series thresholds, tangent-space gradients."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from builders import axis_angles_at, rotations_at

from ttp.geometry._series import SeriesFunction

F64 = torch.float64


def to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(F64).numpy()


def assert_close(actual: torch.Tensor, expected, tol: dict[str, float]) -> None:
    """``actual`` (any dtype/device) against a float64 reference, with the dtype's tolerances."""
    expected = torch.tensor(np.array(expected), dtype=F64)
    torch.testing.assert_close(actual.detach().cpu().to(F64), expected, **tol)


def unit(axis) -> torch.Tensor:
    a = torch.as_tensor(axis, dtype=F64)
    return a / a.norm()


def threshold_angles(
    series: tuple[SeriesFunction, ...], dtype: torch.dtype, to_angle: Callable[[float], float]
) -> list[float]:
    """Each series' switch angle and angles just either side of it (1e-4 relative)."""
    out = []
    for s in series:
        t = to_angle(s.threshold(dtype))
        out += [t * (1 - 1e-4), t, t * (1 + 1e-4)]
    return out


def from_axis_angles(angles, dtype, generator):
    return axis_angles_at(angles, generator=generator).to(dtype)


def from_rotations(angles, dtype, generator):
    return rotations_at(angles, generator=generator, dtype=dtype)


def asin_angle(x: float) -> float:
    return math.asin(math.sqrt(x))


def weighted_gradient(fn, x: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """The gradient of ``sum(fn(x) * M)`` for a fixed random ``M``, the same for every row."""
    x = x.detach().clone().requires_grad_()
    out = fn(x)
    M = torch.randn(out.shape[1:], generator=torch.Generator().manual_seed(seed), dtype=F64)
    (g,) = torch.autograd.grad((out * M.to(out.dtype)).sum(), x)
    return g.to(F64)


def tangent_part(G: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """The projection of a Euclidean gradient onto the tangent space of SO(3) at ``R``."""
    A = R.transpose(-1, -2) @ G
    return R @ (0.5 * (A - A.transpose(-1, -2)))
