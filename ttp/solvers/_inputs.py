"""Argument checks and broadcasting shared by the solvers."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ttp.geometry.validation import ShapeError, check_tensor, format_shape


class Correspondences(NamedTuple):
    """Validated solver inputs, broadcast to the batch.

    Attributes:
        points2d: (B, N, 2) image points.
        visibility: (B, N) weights in [0, 1].
        template: (B, N, 3) template (possibly an expanded view).
        basis: (B, K, N, 3) deformation basis (possibly an expanded view); K may be 0.
        gamma: () or (B,) ridge weight.
    """

    points2d: torch.Tensor
    visibility: torch.Tensor
    template: torch.Tensor
    basis: torch.Tensor
    gamma: torch.Tensor

    @property
    def num_modes(self) -> int:
        return self.basis.shape[1]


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
    if not bool(torch.isfinite(x).all()):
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
    """Check shapes, dtypes and devices and broadcast template, basis and visibility."""
    sizes = check_tensor(points2d, "points2d", ("B", "N", 2))
    _check_unbatched_or_batched(template, "template", ("N", 3), sizes)
    batch, n = sizes["B"], sizes["N"]
    dtype, device = points2d.dtype, points2d.device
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
    if not isinstance(gamma, torch.Tensor) and not gamma >= 0:
        raise ValueError(f"gamma: expected a non-negative ridge weight, got {gamma!r}")

    template_b = template.expand(batch, n, 3) if template.ndim == 2 else template
    if basis is None:
        basis_b = points2d.new_zeros(batch, 0, n, 3)
    elif basis.ndim == 3:
        basis_b = basis.expand(batch, *basis.shape)
    else:
        basis_b = basis
    visibility_b = points2d.new_ones(batch, n) if visibility is None else visibility
    gamma_t = gamma if isinstance(gamma, torch.Tensor) else points2d.new_tensor(float(gamma))
    return Correspondences(points2d, visibility_b, template_b, basis_b, gamma_t)
