r"""The rotation nearest to a matrix (special Procrustes), and the scaled rotation nearest to an
affine camera: the one home of these projections for the whole library.

Every function accepts any leading batch dimensions and follows the input's dtype and device.
"""

from __future__ import annotations

import torch

from .validation import check_tensor

__all__ = ["affine_to_weak_perspective", "nearest_rotation"]


class _SpecialProcrustes(torch.autograd.Function):
    r"""The rotation closest to a 3x3 matrix, with a backward that stays finite when singular.

    For :math:`M = U D V^\top` and :math:`S = \operatorname{diag}(1, 1, \det U V^\top)`,
    :math:`R = U S V^\top`. With :math:`d' = D S` (signed singular values),
    :math:`B = V^\top R^\top G V` for the upstream gradient :math:`G` and
    :math:`K_{ij} = (B_{ij} - B_{ji}) / (d'_i + d'_j)` (zero on the diagonal), the gradient is
    :math:`R V K V^\top`. Where :math:`d'_i + d'_j \le \varepsilon\, d'_1` the rotation is not
    unique in that plane (a rank-deficient or zero :math:`M`, e.g. all points equal) and
    :math:`K_{ij}` is taken as 0, so the gradient is finite.

    ``forward`` returns ``(R, V, d')``; only ``R`` is differentiable.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(matrix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        u, d, vh = torch.linalg.svd(matrix)
        sign = torch.where(torch.linalg.det(u @ vh) < 0, -1.0, 1.0).to(d.dtype)  # (...,)
        s = torch.cat([torch.ones_like(d[..., :2]), sign[..., None]], dim=-1)  # (..., 3)
        rotation = (u * s[..., None, :]) @ vh
        return rotation, vh.transpose(-1, -2), d * s

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        rotation, v, signed = output
        ctx.mark_non_differentiable(v, signed)
        ctx.save_for_backward(rotation, v, signed)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor, _v: torch.Tensor, _d: torch.Tensor) -> torch.Tensor:
        rotation, v, signed = ctx.saved_tensors
        b = v.transpose(-1, -2) @ rotation.transpose(-1, -2) @ grad @ v
        denominator = signed[..., :, None] + signed[..., None, :]  # (..., 3, 3)
        floor = torch.finfo(signed.dtype).eps * signed[..., :1, None].abs()
        singular = denominator <= floor
        safe = torch.where(singular, torch.ones_like(denominator), denominator)
        k = torch.where(singular, torch.zeros_like(b), (b - b.transpose(-1, -2)) / safe)
        return rotation @ v @ k @ v.transpose(-1, -2)


def nearest_rotation(matrix: torch.Tensor, *, allow_reflection: bool = False) -> torch.Tensor:
    r"""The rotation nearest to a 3x3 matrix in the Frobenius norm (special Procrustes).

    .. math::
        R^* = \arg\min_{R \in SO(3)} \| R - M \|_F = U S V^\top,\quad
        M = U D V^\top,\quad S = \operatorname{diag}(1, 1, \det U V^\top)

    (roma's ``special_procrustes``; Umeyama 1991). The sign correction flips the direction of
    the smallest singular value, so :math:`\det R^* = +1`. With ``allow_reflection`` the
    nearest orthogonal matrix :math:`U V^\top` is returned instead (it may have determinant
    -1), as alignments that cannot tell an object from its mirror image need.

    Maximising :math:`\operatorname{tr}(R^\top M)` gives the same :math:`R^*`, so
    ``nearest_rotation(cross_covariance)`` is the rotation of a Kabsch alignment.

    Args:
        matrix: (..., 3, 3) matrices.
        allow_reflection: return the nearest orthogonal matrix rather than rotation.

    Returns:
        (..., 3, 3) rotations (orthogonal matrices with ``allow_reflection``).

    Note:
        Differentiable. The rotation's backward is written out so that it stays finite where
        ``matrix`` is singular (rank below 2, e.g. zero): there the rotation is not unique
        and the gradient in the undetermined directions is taken as 0. The SVD's own
        backward is used with ``allow_reflection``, which is not finite there.

    Example:
        >>> from ttp.geometry import so3_exp
        >>> R = so3_exp(torch.tensor([0.1, 0.2, 0.3]))
        >>> torch.allclose(nearest_rotation(2.0 * R + 1e-4 * torch.randn(3, 3)), R, atol=1e-3)
        True
        >>> torch.linalg.det(nearest_rotation(-torch.eye(3)))
        tensor(1.)
    """
    check_tensor(matrix, "matrix", (..., 3, 3))
    if allow_reflection:
        u, _, vh = torch.linalg.svd(matrix)
        return u @ vh
    return _SpecialProcrustes.apply(matrix)[0]


def affine_to_weak_perspective(affine: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The scaled rotation nearest to the 2x3 linear part of an affine camera.

    For :math:`A = U \Sigma V^\top` (:math:`\Sigma` 2x2), the nearest matrix with orthonormal
    rows is :math:`U V^\top`; its rows are the rotation's first two, the cross product of them
    the third, and the scale is the mean of the two singular values,
    :math:`s = (\sigma_1 + \sigma_2) / 2`. This is how a weak-perspective camera is recovered
    from a least-squares affine fit (the solvers' closed-form start, the rows of a rigid
    factorisation).

    Args:
        affine: (..., 2, 3) affine camera rows.

    Returns:
        ``(rotation (..., 3, 3), scale (...,))``; the scale is not floored.

    Example:
        >>> from ttp.geometry import so3_exp
        >>> R = so3_exp(torch.tensor([0.1, 0.2, 0.3]))
        >>> rotation, scale = affine_to_weak_perspective(0.5 * R[:2])
        >>> torch.allclose(rotation, R, atol=1e-6), round(float(scale), 4)
        (True, 0.5)
    """
    check_tensor(affine, "affine", (..., 2, 3))
    u, s, vh = torch.linalg.svd(affine, full_matrices=False)
    rows = u @ vh
    third = torch.linalg.cross(rows[..., 0, :], rows[..., 1, :], dim=-1)
    return torch.cat((rows, third[..., None, :]), dim=-2), s.mean(-1)
