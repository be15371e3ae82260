"""Argument checks and broadcasting shared by the solvers."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ttp.geometry.validation import (
    ShapeError,
    all_finite,
    as_dtype_of,
    check_tensor,
    format_shape,
)


class Correspondences(NamedTuple):
    """Validated solver inputs. Template and basis stay shared when they are shared: the
    math broadcasts them (see ``deform``) instead of copying them per
    sample.

    Attributes:
        points2d: (B, N, 2) image points.
        visibility: (B, N) weights in [0, 1].
        template: (N, 3) or (B, N, 3) template.
        basis: (K, N, 3) or (B, K, N, 3) deformation basis; K may be 0.
        gamma: () or (B,) ridge weight.
    """

    points2d: torch.Tensor
    visibility: torch.Tensor
    template: torch.Tensor
    basis: torch.Tensor
    gamma: torch.Tensor

    @property
    def num_modes(self) -> int:
        return self.basis.shape[-3]

    @property
    def ridge_weight(self) -> torch.Tensor:
        """``gamma`` shaped to scale (B, K) coefficients: () or (B, 1)."""
        return self.gamma.reshape(-1, 1) if self.gamma.ndim else self.gamma

    def objective(self, projected: torch.Tensor, coefficients: torch.Tensor) -> torch.Tensor:
        """(B,) ``l = sum_i v_i |u_i - projected_i|^2 + gamma |c|^2`` (differentiable)."""
        r = self.points2d - projected
        value = (self.visibility * (r * r).sum(-1)).sum(-1)
        if self.num_modes:
            value = value + (self.ridge_weight * coefficients * coefficients).sum(-1)
        return value

    def deform(self, coefficients: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) ``T + B c`` for coefficients (B, K)."""
        batch = self.points2d.shape[0]
        template = self.template.expand(batch, *self.template.shape[-2:])
        if self.num_modes == 0:
            return template
        equation = "knd,bk->bnd" if self.basis.ndim == 3 else "bknd,bk->bnd"
        return template + torch.einsum(equation, self.basis, coefficients)


def _check_unbatched_or_batched(
    x: object, name: str, spec: tuple[object, ...], sizes: dict[str, int]
) -> None:
    """Accept ``spec`` or ``("B", *spec)``; the message names both."""
    batched = ("B", *spec)
    want = batched if isinstance(x, torch.Tensor) and x.ndim == len(batched) else spec
    try:
        check_tensor(x, name, want, sizes=sizes)
    except ShapeError:
        named = {k: v for k, v in sizes.items() if k in batched}
        hint = ", ".join(f"{k}={v}" for k, v in named.items())
        raise ShapeError(
            f"{name}: expected shape {format_shape(spec)} or {format_shape(batched)} "
            f"with {hint}, got {format_shape(tuple(x.shape))}"
        ) from None


def _check_finite(x: torch.Tensor, name: str) -> None:
    if not all_finite(x):
        raise ValueError(f"{name}: expected finite values, got NaN or Inf")


def prepare(
    points2d: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor | None,
    visibility: torch.Tensor | None,
    gamma: float | torch.Tensor,
    *,
    check_values: bool,
) -> Correspondences:
    """Check shapes, dtypes and devices and broadcast template, basis and visibility.

    ``points2d`` sets the dtype: template, basis, visibility and a tensor gamma of another
    floating dtype are cast to it (differentiably), and a bool visibility becomes 0/1 weights.
    """
    sizes = check_tensor(points2d, "points2d", ("B", "N", 2))
    dtype, device = points2d.dtype, points2d.device
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(
            f"points2d: expected float32 or float64 (the solve's linear algebra has no "
            f"{dtype} kernels), got {dtype}"
        )
    template, basis, visibility, gamma = (
        as_dtype_of(x, points2d) for x in (template, basis, visibility, gamma)
    )
    _check_unbatched_or_batched(template, "template", ("N", 3), sizes)
    batch, n = sizes["B"], sizes["N"]
    named = {"template": template}
    if basis is not None:
        _check_unbatched_or_batched(basis, "basis", ("K", "N", 3), sizes)
        named["basis"] = basis
    if visibility is not None:
        check_tensor(visibility, "visibility", ("B", "N"), sizes=sizes)
        named["visibility"] = visibility
    if isinstance(gamma, torch.Tensor):
        if gamma.ndim > 1 or (gamma.ndim == 1 and gamma.shape[0] != batch):
            raise ShapeError(
                f"gamma: expected a float, a 0-d tensor or shape ({batch},), "
                f"got {tuple(gamma.shape)}"
            )
        check_tensor(gamma, "gamma", (...,))
        named["gamma"] = gamma
    for name, t in named.items():
        if t.dtype != dtype or t.device != device:
            raise TypeError(
                f"{name}: expected dtype {dtype} on {device} like points2d, "
                f"got {t.dtype} on {t.device}"
            )

    if check_values:
        for name, t in (("points2d", points2d), *named.items()):
            _check_finite(t, name)
        if visibility is not None and bool(((visibility < 0) | (visibility > 1)).any()):
            raise ValueError("visibility: expected values in [0, 1]")
        if isinstance(gamma, torch.Tensor) and bool((gamma < 0).any()):
            raise ValueError("gamma: expected a non-negative ridge weight")
    if not isinstance(gamma, torch.Tensor):
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)):
            raise TypeError(f"gamma: expected a float or a tensor, got {type(gamma).__name__}")
        if not math.isfinite(gamma) or gamma < 0:
            raise ValueError(f"gamma: expected a finite non-negative ridge weight, got {gamma!r}")

    basis = points2d.new_zeros(0, n, 3) if basis is None else basis
    visibility = points2d.new_ones(batch, n) if visibility is None else visibility
    gamma_t = gamma if isinstance(gamma, torch.Tensor) else points2d.new_tensor(float(gamma))
    return Correspondences(points2d, visibility, template, basis, gamma_t)
