"""Helpers shared by the losses: reductions, guarded means and norms, argument checks.

Every loss computes one value per sample, ``(B,)``, and reduces it over the batch with
:func:`reduce_loss`. Means over a variable number of items (visible points, mask pixels) go
through :func:`weighted_mean`, which returns 0 with zero gradients where the weights sum to
zero, by substituting a safe denominator before dividing and selecting afterwards.
"""

from __future__ import annotations

import torch

from ttp.geometry.validation import as_dtype_of, check_choice, check_tensor, check_values

REDUCTIONS = ("none", "mean", "sum")


def check_reduction(reduction: object) -> None:
    """Raise a :class:`ValueError` listing ``"none"``, ``"mean"``, ``"sum"`` otherwise."""
    check_choice(reduction, "reduction", REDUCTIONS)


def reduce_loss(values: torch.Tensor, reduction: str) -> torch.Tensor:
    """``(B,)`` per-sample values reduced over the batch: as they are, their mean or sum.

    The mean of an empty batch is 0 (``torch.mean`` would give NaN).
    """
    if reduction == "none":
        return values
    if reduction == "sum" or values.numel() == 0:
        return values.sum()
    return values.mean()


def weighted_mean(values: torch.Tensor, weights: torch.Tensor | None, dim: int) -> torch.Tensor:
    r"""``sum(w x) / sum(w)`` over ``dim``, and 0 (zero gradients) where ``sum(w) = 0``.

    Without weights it is the plain mean (and 0 over an empty dimension).
    """
    if weights is None:
        if values.shape[dim] == 0:
            return values.sum(dim)
        return values.mean(dim)
    total = weights.sum(dim)
    empty = total <= 0
    safe = torch.where(empty, torch.ones_like(total), total)
    return torch.where(empty, torch.zeros_like(total), (weights * values).sum(dim) / safe)


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(x)`` for ``x >= 0``, with the gradient 0 (not inf or NaN) at ``x = 0``."""
    positive = x > 0
    safe = torch.where(positive, x, torch.ones_like(x))
    return torch.where(positive, safe.sqrt(), torch.zeros_like(x))


def check_like(x: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str) -> None:
    """Raise a :class:`TypeError` unless ``x`` has the dtype and device of ``ref``."""
    if x.dtype != ref.dtype or x.device != ref.device:
        raise TypeError(
            f"{name}: expected dtype {ref.dtype} on {ref.device} like {ref_name}, "
            f"got {x.dtype} on {x.device}"
        )


def check_input(
    x: object,
    name: str,
    shape: tuple,
    sizes: dict[str, int],
    ref: torch.Tensor | None = None,
    ref_name: str = "",
    *,
    low: float | None = None,
    high: float | None = None,
) -> torch.Tensor:
    """``x`` cast to ``ref``'s dtype when it is bool or another float
    (:func:`~ttp.geometry.as_dtype_of`), checked by :func:`~ttp.geometry.check_tensor`
    (floating), on ``ref``'s device, finite and within ``[low, high]``
    (:func:`~ttp.geometry.check_values`). Use the returned tensor."""
    if ref is not None:
        x = as_dtype_of(x, ref)
    check_tensor(x, name, shape, sizes=sizes)
    if ref is not None:
        check_like(x, name, ref, ref_name)
    check_values(x, name, low=low, high=high)
    return x
