r"""The as-rigid-as-possible (ARAP) energy of deformed meshes, with clamped cotangent weights.

For a template :math:`T` and a deformed mesh :math:`V` with the same connectivity
(Sorkine & Alexa, *As-rigid-as-possible surface modeling*, SGP 2007):

.. math::
    E(V) = \sum_i \sum_{j \in \mathcal N(i)} w_{ij}\,
    \big\| (V_i - V_j) - R_i (T_i - T_j) \big\|^2, \qquad
    R_i = \operatorname*{arg\,min}_{R \in SO(3)} \sum_{j \in \mathcal N(i)} w_{ij}
    \big\| (V_i - V_j) - R (T_i - T_j) \big\|^2

with :math:`\mathcal N(i)` the one-ring of vertex :math:`i` and :math:`w_{ij} = \max(0,
L_{ij})`, :math:`L` libigl's cotangent matrix (``igl.cotmatrix``; off-diagonal
:math:`\tfrac12(\cot\alpha_{ij} + \cot\beta_{ij})`). The clamp matters: an obtuse pair of
opposite angles makes :math:`L_{ij} < 0` (13% of the CUB bird template's weights, down to
-4.5), and with negative weights :math:`E` is indefinite, so minimising it can blow a mesh up.
"""

from __future__ import annotations

import torch
from torch import nn

from ttp.geometry import nearest_rotation
from ttp.geometry.validation import check_tensor, check_values

from ._common import check_reduction, reduce_loss, safe_sqrt

__all__ = ["ARAPLoss"]


class ARAPLoss(nn.Module):
    r"""ARAP energies of deformed meshes against a template, with precomputed weights.

    The cotangent weights and the one-ring neighbourhoods are computed once, here, from the
    template; every call then takes any batch of deformed meshes (the batch size may change
    between calls).

    The best rotations :math:`R_i` are the Kabsch solution: with
    :math:`S_i = \sum_j w_{ij} (T_i - T_j)(V_i - V_j)^\top = U \Sigma W^\top` (batched SVD),
    :math:`R_i = W \operatorname{diag}(1, 1, \det(W U^\top))\, U^\top`, the reflection fixed by
    flipping the direction of the smallest singular value. They are computed without
    gradients and held constant in the backward. For the (default) squared energy this is
    the exact gradient: :math:`E(V) = \min_R f(V, R)`, and by the envelope theorem
    :math:`\nabla E = \partial f / \partial V` at the minimiser, so :math:`dR/dV` is not
    needed. It also avoids the SVD backward, which divides by differences of singular values
    and is NaN at repeated ones (an undeformed mesh, a flat or symmetric neighbourhood).
    Second derivatives (double backward) miss the :math:`dR/dV` term.

    With ``squared=False`` the norms are not squared (the variant of the TTP paper, with
    ``normalize=True``); the rotations are still those of the squared local step, held
    constant, so the gradient is the partial derivative at those rotations.

    Regularising a deformation basis: the same class scores each component :math:`k` as the
    deformation :math:`T + B_k` (:meth:`basis_loss`).

    Args:
        template_verts: (N, 3) template vertices.
        faces: (F, 3) int64 triangles, counter-clockwise seen from outside.
        squared: square the norms (the energy above), or not (TTP's variant).
        normalize: divide the energy by N (TTP's variant).

    Raises:
        ShapeError: ``template_verts`` or ``faces`` of the wrong shape.
        TypeError: a non-floating ``template_verts`` or non-integer ``faces``.
        ValueError: face indices outside ``[0, N)``, or a degenerate face (non-finite
            cotangents).

    Example:
        >>> import trimesh
        >>> mesh = trimesh.creation.icosphere(subdivisions=1)
        >>> T = torch.as_tensor(mesh.vertices, dtype=torch.float64)
        >>> arap = ARAPLoss(T, torch.as_tensor(mesh.faces))
        >>> R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        ...                  dtype=torch.float64)
        >>> rigid = (T @ R.T + 0.5)[None]
        >>> stretched = (T * torch.tensor([1.2, 1.0, 1.0], dtype=torch.float64))[None]
        >>> bool(arap(rigid) < 1e-12), bool(arap(stretched) > 1e-3)
        (True, True)
    """

    template: torch.Tensor
    edge_index: torch.Tensor
    weights: torch.Tensor
    template_edges: torch.Tensor

    def __init__(
        self,
        template_verts: torch.Tensor,
        faces: torch.Tensor,
        *,
        squared: bool = True,
        normalize: bool = False,
    ) -> None:
        super().__init__()
        import igl
        import numpy as np

        check_tensor(template_verts, "template_verts", ("N", 3))
        check_tensor(faces, "faces", (None, 3), floating=False)
        num_verts = template_verts.shape[0]
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= num_verts):
            raise ValueError(
                f"faces: indices must lie in [0, {num_verts}), got "
                f"[{int(faces.min())}, {int(faces.max())}]"
            )
        verts64 = template_verts.detach().cpu().to(torch.float64).numpy()
        faces64 = faces.detach().cpu().to(torch.int64).numpy()
        laplacian = igl.cotmatrix(verts64, faces64).tocoo()
        if not np.isfinite(laplacian.data).all():
            raise ValueError("faces: a degenerate face gives non-finite cotangent weights")
        keep = (laplacian.row != laplacian.col) & (laplacian.data > 0)  # w = max(0, L)
        rows = torch.as_tensor(laplacian.row[keep], dtype=torch.int64)
        cols = torch.as_tensor(laplacian.col[keep], dtype=torch.int64)
        weights = torch.as_tensor(laplacian.data[keep], dtype=torch.float64)
        device, dtype = template_verts.device, template_verts.dtype
        template = template_verts.detach().clone()
        edge_index = torch.stack((rows, cols)).to(device)
        self.register_buffer("template", template)
        self.register_buffer("edge_index", edge_index)
        self.register_buffer("weights", weights.to(device=device, dtype=dtype))
        self.register_buffer("template_edges", template[edge_index[0]] - template[edge_index[1]])
        self.squared = bool(squared)
        self.normalize = bool(normalize)

    @property
    def num_verts(self) -> int:
        """N, the number of template vertices."""
        return self.template.shape[0]

    def extra_repr(self) -> str:
        return (
            f"num_verts={self.num_verts}, num_edges={self.edge_index.shape[1]}, "
            f"squared={self.squared}, normalize={self.normalize}"
        )

    def _check_verts(self, verts: object, name: str, batch: str = "B") -> None:
        check_tensor(verts, name, (batch, self.num_verts, 3))
        if verts.device != self.template.device:
            raise TypeError(
                f"{name}: expected device {self.template.device} like the template, "
                f"got {verts.device}"
            )
        if verts.dtype not in (torch.float32, torch.float64):
            raise TypeError(
                f"{name}: expected float32 or float64 (the SVD needs it), got {verts.dtype}"
            )
        check_values(verts, name)

    def best_rotations(self, verts: torch.Tensor) -> torch.Tensor:
        r"""The rotations :math:`R_i` of the local step (Kabsch), without gradients.

        Args:
            verts: (B, N, 3) deformed vertices.

        Returns:
            (B, N, 3, 3) rotations, detached.

        Note:
            A vertex whose one-ring has only zero weights has :math:`S_i = 0`; its rotation is
            whatever the SVD of zero gives (it does not enter the energy).
        """
        self._check_verts(verts, "verts")
        with torch.no_grad():
            return self._rotations(verts.detach())

    def _rotations(self, verts: torch.Tensor) -> torch.Tensor:
        i, j = self.edge_index
        edges = verts[:, i] - verts[:, j]  # (B, E, 3)
        weighted = self.weights.to(verts.dtype)[:, None] * self.template_edges.to(verts.dtype)
        outer = weighted[None, :, :, None] * edges[:, :, None, :]  # (B, E, 3, 3)
        covariance = verts.new_zeros(verts.shape[0], self.num_verts, 3, 3)
        covariance.index_add_(1, i, outer)
        # S_i = U D V^T gives R_i = V U^T (Sorkine & Alexa): the nearest rotation's transpose
        return nearest_rotation(covariance).transpose(-1, -2)

    def forward(self, verts: torch.Tensor, *, reduction: str = "mean") -> torch.Tensor:
        r"""The ARAP energies of a batch of deformed meshes.

        Args:
            verts: (B, N, 3) deformed vertices, object frame, on the template's device (any
                floating dtype; the precomputed weights are cast to it).
            reduction: ``"none"`` (the (B,) energies), ``"mean"`` or ``"sum"`` over the batch.

        Returns:
            (B,) or () energies, differentiable in ``verts``.
        """
        self._check_verts(verts, "verts")
        check_reduction(reduction)
        i, j = self.edge_index
        with torch.no_grad():
            rotations = self._rotations(verts.detach())
        rotated = torch.einsum("beij,ej->bei", rotations[:, i], self.template_edges.to(verts.dtype))
        residual = (verts[:, i] - verts[:, j]) - rotated
        squared = (residual * residual).sum(-1)  # (B, E)
        per_edge = squared if self.squared else safe_sqrt(squared)
        energy = (self.weights.to(verts.dtype) * per_edge).sum(-1)
        if self.normalize:
            energy = energy / self.num_verts
        return reduce_loss(energy, reduction)

    def basis_loss(self, basis: torch.Tensor, *, reduction: str = "mean") -> torch.Tensor:
        r"""ARAP energies of the deformations :math:`T + B_k`, one per basis component.

        Args:
            basis: (K, N, 3) deformation basis (offsets from the template).
            reduction: ``"none"`` (the (K,) energies), ``"mean"`` or ``"sum"`` over them.

        Returns:
            (K,) or () energies, differentiable in ``basis``.
        """
        self._check_verts(basis, "basis", "K")
        return self(self.template.to(basis.dtype)[None] + basis, reduction=reduction)
