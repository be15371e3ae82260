"""Input checks and small helpers shared by the NR-SfM modules (not public)."""

from __future__ import annotations

import torch

from ttp.geometry.validation import as_dtype_of, check_tensor


def _check_points(
    points2d: object, visibility: object | None, name: str = "points2d"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Check ``points2d`` (F, P, 2) (called ``name`` in errors) and ``visibility`` (F, P; a
    bool or other floating mask is cast to the points' dtype); return visibility (ones if
    None)."""
    sizes = check_tensor(points2d, name, ("F", "P", 2))
    if visibility is None:
        return points2d, points2d.new_ones(sizes["F"], sizes["P"])
    visibility = as_dtype_of(visibility, points2d)
    check_tensor(visibility, "visibility", ("F", "P"), sizes=sizes)
    if visibility.dtype != points2d.dtype or visibility.device != points2d.device:
        raise TypeError(
            f"visibility: expected dtype {points2d.dtype} on {points2d.device} like {name}, "
            f"got {visibility.dtype} on {visibility.device}"
        )
    return points2d, visibility


def _check_values(points2d: torch.Tensor, visibility: torch.Tensor, name: str = "points2d") -> None:
    """Value checks at the (non-hot-path) fitting entries: finite visible points, v in [0, 1].
    Points with visibility 0 may hold anything (NaN included): they are never read."""
    if not bool(torch.isfinite(visibility).all()):
        raise ValueError("visibility: expected finite values, got NaN or Inf")
    if bool(((visibility < 0) | (visibility > 1)).any()):
        raise ValueError("visibility: expected values in [0, 1]")
    seen = visibility > 0
    if not bool(torch.isfinite(points2d[seen]).all()):
        raise ValueError(f"{name}: expected finite values where visibility > 0, got NaN or Inf")


def _non_negative_float(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ValueError(f"{name}: expected a non-negative float, got {value!r}")
    return value


def _positive_int(value: object, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return value


def _masked(points2d: torch.Tensor, visibility: torch.Tensor) -> torch.Tensor:
    """``points2d`` with the invisible entries replaced by 0 (they may be garbage or NaN)."""
    return torch.where(visibility[..., None] > 0, points2d, torch.zeros_like(points2d))


def _spread(points2d: torch.Tensor, visibility: torch.Tensor) -> torch.Tensor:
    """(F,) ``sum_i v_i |u_i - mean_v(u)|^2`` per image."""
    total = visibility.sum(-1).clamp(min=torch.finfo(points2d.dtype).tiny)
    mean = (visibility[..., None] * points2d).sum(1) / total[:, None]
    return (visibility * ((points2d - mean[:, None]) ** 2).sum(-1)).sum(-1)
