"""Argument checks shared by every public entry point of ``ttp``.

They read shapes and dtypes only, never tensor values, so they cost nothing on the hot path.
Value checks (finite, orthonormal) are separate helpers that callers use explicitly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "ShapeError",
    "all_finite",
    "as_dtype_of",
    "check_choice",
    "check_faces",
    "check_rotation",
    "check_tensor",
    "check_values",
    "format_shape",
    "rotation_tolerance",
]


class ShapeError(ValueError):
    """A tensor argument has the wrong shape. Subclasses :class:`ValueError`."""


_ANY = None  # one dimension of any size in a shape spec
_LEADING = Ellipsis  # any number of leading dimensions (only first in a spec)


def format_shape(spec: Sequence[int | str | type(Ellipsis) | None]) -> str:
    """Render a shape spec such as ``(..., 3, 3)`` or ``("B", "N", 2)`` for messages.

    Example:
        >>> format_shape((..., 3, 3))
        '(..., 3, 3)'
        >>> format_shape(("B", None, 2))
        '(B, *, 2)'
    """
    parts = []
    for dim in spec:
        if dim is Ellipsis:
            parts.append("...")
        elif dim is None:
            parts.append("*")
        else:
            parts.append(str(dim))
    return "(" + ", ".join(parts) + (",)" if len(parts) == 1 else ")")


def as_dtype_of(x: object, like: torch.Tensor) -> object:
    """A bool tensor, or a floating one of another dtype, as the dtype of ``like``
    (differentiably); anything else unchanged, for the checks that follow to name.

    This is the library's rule for secondary inputs: the main input of a function (the points
    of a solver, the prediction of a loss or metric) sets the dtype, a bool mask or visibility
    is 0/1 weights, and other float dtypes are cast to it. Integer tensors stay errors: an
    integer mask is more often a 0-255 image than a 0/1 one.

    Example:
        >>> as_dtype_of(torch.tensor([True, False]), torch.zeros(1, dtype=torch.float64))
        tensor([1., 0.], dtype=torch.float64)
    """
    if isinstance(x, torch.Tensor) and isinstance(like, torch.Tensor) and x.dtype != like.dtype:
        if x.dtype == torch.bool or (x.is_floating_point() and like.is_floating_point()):
            return x.to(like.dtype)
    return x


def check_tensor(
    x: object,
    name: str,
    shape: Sequence[int | str | type(Ellipsis) | None],
    *,
    floating: bool = True,
    sizes: dict[str, int] | None = None,
) -> dict[str, int]:
    """Check that ``x`` is a tensor of the given shape (and a floating dtype).

    Args:
        x: the argument to check.
        name: the argument's name, used in the error message.
        shape: the expected shape. Integers must match exactly; ``None`` matches any size;
            a string names a size that must agree with earlier uses of the same name (in this
            call or in ``sizes``); ``...`` as the first entry allows any leading dimensions.
        floating: require a floating-point dtype (otherwise an integer dtype is required).
        sizes: named sizes already bound by earlier checks; updated and returned.

    Returns:
        The dictionary of named sizes, including those bound by this check.

    Raises:
        TypeError: ``x`` is not a tensor, or its dtype is of the wrong kind.
        ShapeError: the shape does not match.

    Example:
        >>> sizes = check_tensor(torch.zeros(4, 10, 3), "points", ("B", "N", 3))
        >>> sizes
        {'B': 4, 'N': 10}
        >>> check_tensor(torch.zeros(4, 9, 2), "uv", ("B", "N", 2), sizes=sizes)
        Traceback (most recent call last):
        ...
        ttp.geometry.validation.ShapeError: uv: expected shape (B, N, 2) with B=4, N=10, ...
    """
    sizes = {} if sizes is None else sizes
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if not floating and (x.is_floating_point() or x.is_complex() or x.dtype == torch.bool):
        raise TypeError(f"{name}: expected an integer tensor, got dtype {x.dtype}")

    spec = list(shape)
    leading = bool(spec) and spec[0] is Ellipsis
    fixed = spec[1:] if leading else spec
    actual = tuple(x.shape)
    ok = len(actual) >= len(fixed) if leading else len(actual) == len(fixed)
    bound = dict(sizes)
    if ok:
        tail = actual[len(actual) - len(fixed) :]
        for want, got in zip(fixed, tail, strict=True):
            if want is None:
                continue
            if isinstance(want, str):
                if bound.setdefault(want, got) != got:
                    ok = False
                    break
            elif want != got:
                ok = False
                break
    if not ok:
        named = {k: v for k, v in sizes.items() if k in fixed}
        hint = " with " + ", ".join(f"{k}={v}" for k, v in named.items()) if named else ""
        raise ShapeError(
            f"{name}: expected shape {format_shape(spec)}{hint}, got {format_shape(actual)}"
        )
    sizes.update(bound)
    return sizes


def check_values(
    tensor: torch.Tensor,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    positive: bool = False,
) -> None:
    """Raise a :class:`ValueError` naming ``name`` unless every value is finite and in range.

    One reduction per condition (on a GPU, one synchronisation each): meant for the entry
    points of metrics and losses, not for inner loops.

    Args:
        tensor: a floating tensor (its shape and dtype checked already).
        name: the argument's name, for the message.
        low: the smallest allowed value, or None.
        high: the largest allowed value, or None.
        positive: the values must be above 0.

    Example:
        >>> check_values(torch.tensor([0.0, 1.0]), "mask", low=0.0, high=1.0)
        >>> check_values(torch.tensor([0.0, 255.0]), "mask", low=0.0, high=1.0)
        Traceback (most recent call last):
        ...
        ValueError: mask: expected values in [0.0, 1.0], got a largest value of 255.0
    """
    if tensor.numel() == 0:
        return
    if not all_finite(tensor):
        bad = int((~torch.isfinite(tensor)).sum())
        raise ValueError(f"{name}: expected finite values, got {bad} NaN or infinite")
    span = f"[{low}, {high}]" if low is not None and high is not None else None
    # the extremes, not a comparison per value (a float reduction is several times faster
    # than one of booleans; NaN is ruled out above), compared as 0-d tensors so that the bound
    # is rounded to the tensor's dtype as an elementwise comparison rounds it
    smallest = tensor.min() if low is not None or positive else None
    if low is not None and bool(smallest < low):
        expected = f"values in {span}" if span else f"values >= {low}"
        raise ValueError(f"{name}: expected {expected}, got a smallest value of {float(smallest)}")
    if high is not None and bool((largest := tensor.max()) > high):
        expected = f"values in {span}" if span else f"values <= {high}"
        raise ValueError(f"{name}: expected {expected}, got a largest value of {float(largest)}")
    if positive and bool(smallest <= 0):
        raise ValueError(
            f"{name}: expected positive values, got a smallest value of {float(smallest)}"
        )


def all_finite(tensor: torch.Tensor) -> bool:
    """Whether every value is finite, by one float reduction (one host sync): the largest
    magnitude is NaN or infinite exactly when some value is (``isfinite(x).all()`` reduces
    booleans, ten times slower on a million values on the CPU). Non-floating tensors are
    always finite.

    Args:
        tensor: any tensor.

    Returns:
        False where a value is NaN or infinite.

    Example:
        >>> all_finite(torch.tensor([1.0, -3.0e38])), all_finite(torch.tensor([0.0, float("nan")]))
        (True, False)
    """
    if tensor.numel() == 0 or not (tensor.is_floating_point() or tensor.is_complex()):
        return True
    return bool(torch.isfinite(tensor.abs().amax()))


def rotation_tolerance(dtype: torch.dtype) -> float:
    """How far from a rotation :func:`check_rotation` lets a matrix be by default:
    ``max(10 sqrt(eps), 1e-4)`` in the largest entry of :math:`R^T R - I` (3.5e-3 in float32,
    1e-4 in float64, so that rotations composed in float32 and cast to float64 pass: twenty
    float32 products drift by about 2e-5)."""
    return max(10 * torch.finfo(dtype).eps ** 0.5, 1e-4)


def check_rotation(rotation: torch.Tensor, name: str, *, tolerance: float | None = None) -> None:
    r"""Raise a :class:`ValueError` naming ``name`` unless every matrix is a rotation:
    finite, orthonormal (:math:`\max |R^\top R - I| \le` ``tolerance``) and of determinant
    +1 (not a reflection).

    Two reductions (a matrix product and a determinant over the batch): cheap at the entry
    of a function, not meant for inner loops.

    Args:
        rotation: (..., 3, 3) floating matrices (the shape checked already).
        name: the argument's name, for the message.
        tolerance: the largest allowed entry of :math:`|R^\top R - I|`; None for
            ``max(10 sqrt(eps), 1e-4)`` of the dtype (3.5e-3 in float32, 1e-4 in float64).

    Example:
        >>> check_rotation(torch.eye(3), "rotation")
        >>> check_rotation(torch.diag(torch.tensor([1.0, 1.0, -1.0])), "rotation")
        Traceback (most recent call last):
        ...
        ValueError: rotation: expected rotation matrices (det +1), got 1 with det -1 (a reflection)
    """
    if rotation.numel() == 0:
        return
    check_values(rotation, name)
    tol = rotation_tolerance(rotation.dtype) if tolerance is None else tolerance
    if rotation.dtype in (torch.float16, torch.bfloat16):  # det has no half kernels on the CPU
        rotation = rotation.float()
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    error = (rotation.transpose(-1, -2) @ rotation - eye).abs().amax((-1, -2))
    if bool((error > tol).any()):
        raise ValueError(
            f"{name}: expected rotation matrices (orthonormal), got {int((error > tol).sum())} "
            f"with |R^T R - I| up to {float(error.max()):.3g} (tolerance {tol:.3g})"
        )
    reflections = torch.linalg.det(rotation) < 0
    if bool(reflections.any()):
        raise ValueError(
            f"{name}: expected rotation matrices (det +1), got {int(reflections.sum())} with "
            "det -1 (a reflection)"
        )


def check_choice(value: object, name: str, choices: Sequence[object]) -> None:
    """Raise a :class:`ValueError` listing the valid choices when ``value`` is not one of them.

    Example:
        >>> check_choice("lm", "method", ("lm", "alternate"))
        >>> check_choice("gd", "method", ("lm", "alternate"))
        Traceback (most recent call last):
        ...
        ValueError: method: expected one of 'lm', 'alternate', got 'gd'
    """
    if value not in choices:
        valid = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{name}: expected one of {valid}, got {value!r}")


def check_faces(faces: object, num_verts: int | None = None, name: str = "faces") -> None:
    """Check a ``(F, 3)`` integer face tensor, and that its indices lie in ``[0, num_verts)``.

    Unlike :func:`check_tensor` this reads the values (two reductions over ``F x 3`` integers),
    since an index out of range would otherwise fail later with an unhelpful message or,
    on some devices, not at all.

    Raises:
        TypeError: ``faces`` is not an integer tensor.
        ShapeError: ``faces`` is not ``(F, 3)``.
        ValueError: an index is negative or not below ``num_verts``.

    Example:
        >>> check_faces(torch.tensor([[0, 1, 2]]), num_verts=3)
        >>> check_faces(torch.tensor([[0, 1, 3]]), num_verts=3)
        Traceback (most recent call last):
        ...
        ValueError: faces: indices must be below the number of vertices 3, got 3
    """
    check_tensor(faces, name, (None, 3), floating=False)
    if num_verts is not None and faces.numel() and int(faces.max()) >= num_verts:
        raise ValueError(
            f"{name}: indices must be below the number of vertices {num_verts}, "
            f"got {int(faces.max())}"
        )
    if faces.numel() and int(faces.min()) < 0:
        raise ValueError(f"{name}: indices must be non-negative, got {int(faces.min())}")
