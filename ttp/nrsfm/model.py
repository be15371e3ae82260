r"""The deformable shape model: a template and a basis whose cameras and coefficients are solved
per image by :class:`~ttp.solvers.PoseDeformSolver`, with the gauge fixed; and the solved
shapes in the object and camera frames."""

from __future__ import annotations

import torch
from torch import nn

from ttp.geometry.validation import ShapeError, check_tensor
from ttp.solvers import PoseDeformSolver, SolverOutput

from ._checks import _check_points, _masked

__all__ = ["DeformableShapeModel", "camera_frame_shapes", "object_frame_shapes"]


def _normalize_shape(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 3) zero mean, unit RMS radius, and the RMS radius it was divided by (a 0-d tensor)."""
    centred = points - points.mean(0)
    rms = (centred * centred).sum(-1).mean().sqrt()
    rms = rms.clamp(min=torch.finfo(points.dtype).tiny)
    return centred / rms, rms


def _rigid_gauge(template: torch.Tensor) -> torch.Tensor:
    """(4, 3P) the deformations a camera can absorb to first order: scaling the template and
    its infinitesimal rotations about x, y and z (translations are removed by centring)."""
    n = template.shape[0]
    axes = torch.eye(3, dtype=template.dtype, device=template.device)
    rotations = [torch.linalg.cross(axes[a].expand(n, 3), template, dim=-1) for a in range(3)]
    return torch.stack([template, *rotations]).reshape(4, 3 * n)


def _project_out(modes: torch.Tensor, gauge: torch.Tensor) -> torch.Tensor:
    """(K, 3P) ``modes`` minus their least-squares component in the span of ``gauge``
    (a ridge of ``eps`` times the Gram matrix' trace keeps a rank-deficient gauge, e.g. a
    collinear template, solvable)."""
    gram = gauge @ gauge.T
    ridge = torch.finfo(gram.dtype).eps * gram.diagonal().sum() + torch.finfo(gram.dtype).tiny
    eye = torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
    weights = torch.linalg.solve(gram + ridge * eye, gauge @ modes.T)  # (4, K)
    return modes - weights.T @ gauge


def _normalized_basis(basis: torch.Tensor, template: torch.Tensor, gauge_fix: bool) -> torch.Tensor:
    """(K, P, 3) the basis centred, without its rigid-gauge part (if asked), unit RMS per mode."""
    k, n = basis.shape[0], basis.shape[1]
    if k == 0:
        return basis
    modes = (basis - basis.mean(1, keepdim=True)).reshape(k, 3 * n)
    if gauge_fix:
        modes = _project_out(modes, _rigid_gauge(template))
    rms = (modes * modes).sum(-1, keepdim=True).div(n).sqrt()
    modes = modes / rms.clamp(min=torch.finfo(basis.dtype).tiny)
    return modes.reshape(k, n, 3)


def object_frame_shapes(output: SolverOutput) -> torch.Tensor:
    r"""(B, N, 3) each image's solved shape in the object frame, in the units of the image
    points: :math:`s\,(X - \bar X)`, the scale applied and the centroid (over all N points)
    removed.

    Args:
        output: a :class:`~ttp.solvers.SolverOutput`.

    Returns:
        (B, N, 3) the scaled, centred shapes :math:`s_b (X_{bi} - \bar X_b)`.

    Example:
        >>> out = PoseDeformSolver()(torch.rand(2, 6, 2), torch.randn(6, 3))
        >>> object_frame_shapes(out).shape
        torch.Size([2, 6, 3])
    """
    if not isinstance(output, SolverOutput):
        raise TypeError(f"output: expected a SolverOutput, got {type(output).__name__}")
    verts = output.vertices - output.vertices.mean(1, keepdim=True)
    return output.scale[:, None, None] * verts


def camera_frame_shapes(output: SolverOutput) -> torch.Tensor:
    r"""(B, N, 3) each image's solved shape in the camera frame: x, y the projections
    :math:`s\,(R X)_{xy} + t` (the image points up to the residual), z the depth
    :math:`s\,(R X)_z` of the weak-perspective camera (:doc:`/conventions`).

    Args:
        output: a :class:`~ttp.solvers.SolverOutput`.

    Returns:
        (B, N, 3) image x, image y and depth of every point.

    Example:
        >>> out = PoseDeformSolver()(torch.rand(2, 6, 2), torch.randn(6, 3))
        >>> cam = camera_frame_shapes(out)
        >>> torch.equal(cam[..., :2], out.projected)
        True
    """
    if not isinstance(output, SolverOutput):
        raise TypeError(f"output: expected a SolverOutput, got {type(output).__name__}")
    depth = output.camera.depth(output.vertices)
    return torch.cat([output.projected, depth[..., None]], -1)


class DeformableShapeModel(nn.Module):
    r"""A template and a deformation basis whose cameras and coefficients are solved per image.

    Holds the parameters ``template`` ``(P, 3)`` and ``basis`` ``(K, P, 3)`` and a
    :class:`~ttp.solvers.PoseDeformSolver`; :meth:`solve` gives every image its
    weak-perspective camera and coefficients for the *normalised* template and basis, which are
    differentiable in the parameters:

    - :meth:`normalized_template`: the template centred and scaled to unit RMS radius (its
      scale and position are the camera's: :math:`s` and :math:`t` absorb them);
    - :meth:`normalized_basis`: every mode centred (a translation is invisible or absorbed by
      :math:`t`), with its least-squares component along the camera's first-order gauge
      removed when ``gauge_fix`` (the template itself, which a change of :math:`s` mimics, and
      its infinitesimal rotations :math:`e_a \times T`, which a change of :math:`R` mimics), and
      scaled to unit RMS.

    This fixes the gauge of the objective: without the unit norm, the ridge
    :math:`\gamma \|c\|^2` could be made arbitrarily small by growing the basis and shrinking
    the coefficients; with it, a coefficient is the mode's amplitude relative to the template
    (:math:`c_k = 0.1` moves the points by 10% of the template's RMS radius) and ``gamma`` has a
    fixed meaning. Without the rigid-gauge projection, modes drift into small rotations that the
    cameras undo, and each image's shape turns in the object frame.

    Args:
        template: (P, 3) initial template (any position and scale).
        basis: (K, P, 3) initial basis, or None for a rigid model (K = 0).
        solver: the per-image solver; default ``PoseDeformSolver(gamma=1e-2)``. Its ``gamma``
            weighs the unit-RMS coefficients against the squared reprojection error, in the
            squared units of the points.
        gauge_fix: remove the rigid gauge from the basis (see above).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> model = DeformableShapeModel(torch.randn(20, 3, generator=g),
        ...                              torch.randn(2, 20, 3, generator=g))
        >>> out = model.solve(torch.rand(5, 20, 2, generator=g))
        >>> out.coefficients.shape, model.normalized_basis().pow(2).sum(-1).mean(-1)
        (torch.Size([5, 2]), tensor([1.0000, 1.0000], grad_fn=<MeanBackward1>))
    """

    def __init__(
        self,
        template: torch.Tensor,
        basis: torch.Tensor | None = None,
        solver: PoseDeformSolver | None = None,
        gauge_fix: bool = True,
    ) -> None:
        super().__init__()
        sizes = check_tensor(template, "template", ("P", 3))
        if sizes["P"] < 4:
            raise ShapeError(
                f"template: expected shape (P, 3) with P >= 4, got {tuple(template.shape)}"
            )
        if basis is None:
            basis = template.new_zeros(0, sizes["P"], 3)
        check_tensor(basis, "basis", ("K", "P", 3), sizes=sizes)
        if basis.dtype != template.dtype or basis.device != template.device:
            raise TypeError(
                f"basis: expected dtype {template.dtype} on {template.device} like template, "
                f"got {basis.dtype} on {basis.device}"
            )
        if solver is not None and not isinstance(solver, PoseDeformSolver):
            raise TypeError(f"solver: expected a PoseDeformSolver, got {type(solver).__name__}")
        self.template = nn.Parameter(template.detach().clone(memory_format=torch.contiguous_format))
        self.basis = nn.Parameter(basis.detach().clone(memory_format=torch.contiguous_format))
        self.solver = PoseDeformSolver(gamma=1e-2) if solver is None else solver
        self.gauge_fix = bool(gauge_fix)

    @property
    def num_points(self) -> int:
        """P, the number of points."""
        return self.template.shape[0]

    @property
    def num_modes(self) -> int:
        """K, the number of deformation modes."""
        return self.basis.shape[0]

    def normalized_template(self) -> torch.Tensor:
        """(P, 3) the template with zero mean and unit RMS radius (what the solver sees)."""
        return _normalize_shape(self.template)[0]

    def normalized_basis(self) -> torch.Tensor:
        """(K, P, 3) the basis centred, without its rigid-gauge part, unit RMS per mode.

        Note:
            A mode that is (numerically) all gauge, or all zero, keeps its tiny remainder
            scaled by at most ``1 / tiny`` of the dtype, never NaN; the solver then sees an
            arbitrary direction for it.
        """
        return _normalized_basis(self.basis, self.normalized_template(), self.gauge_fix)

    def solve(
        self,
        points2d: torch.Tensor,
        visibility: torch.Tensor | None = None,
        *,
        initial: SolverOutput | None = None,
    ) -> SolverOutput:
        """Solve every image's camera and coefficients (differentiable in the parameters).

        Args:
            points2d: (B, P, 2) image points; entries with visibility 0 may hold anything (NaN
                included): they are replaced by 0 before the solve, so they receive no gradient.
            visibility: (B, P) weights in [0, 1], or None for all ones.
            initial: a previous solve's output to start from (see
                :class:`~ttp.solvers.PoseDeformSolver`), or None.

        Returns:
            The solver's :class:`~ttp.solvers.SolverOutput` for the normalised template
            and basis.
        """
        if visibility is not None:
            points2d, visibility = _check_points(points2d, visibility)
            points2d = _masked(points2d, visibility)
        basis = self.normalized_basis() if self.num_modes else None
        if initial is None:  # a solver of another kind (e.g. a user's) need not take it
            return self.solver(points2d, self.normalized_template(), basis, visibility)
        return self.solver(points2d, self.normalized_template(), basis, visibility, initial=initial)

    def forward(
        self, points2d: torch.Tensor, visibility: torch.Tensor | None = None
    ) -> SolverOutput:
        """The same as :meth:`solve`."""
        return self.solve(points2d, visibility)

    def add_modes(self, modes: torch.Tensor) -> None:
        """Append modes to the basis (a new ``basis`` parameter: rebuild any optimiser).

        Args:
            modes: (M, P, 3) new modes (any scale; they are normalised like the others).
        """
        check_tensor(modes, "modes", (None, self.num_points, 3))
        self.basis = nn.Parameter(torch.cat([self.basis.detach(), modes.detach().to(self.basis)]))
