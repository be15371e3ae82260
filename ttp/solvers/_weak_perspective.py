r"""The weak-perspective pose-and-deformation objective: residuals, Jacobians, Hessians, LM.

For one sample, with :math:`X_i = T_i + B_i c`, :math:`Y_i = R X_i` and
:math:`\hat u_i = s\,(Y_i)_{xy} + t`,

.. math::
    l = \sum_i v_i \|u_i - \hat u_i\|^2 + \gamma \|c\|^2 .

Local coordinates at a state are :math:`\delta = (\omega, \delta t, \delta\sigma, \delta c)`
(D = 6 + K), retracted as :math:`R \leftarrow \exp(\hat\omega) R`, :math:`t \leftarrow t +
\delta t`, :math:`s \leftarrow s\, e^{\delta\sigma}`, :math:`c \leftarrow c + \delta c`; the scale
stays positive. Every function here works on the whole batch at once; a boolean ``free`` of
length D selects the solved coordinates (the rest are held fixed).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ttp.geometry import affine_to_weak_perspective, so3_exp

from ._inputs import Correspondences


class State(NamedTuple):
    """A batch of solver states: rotation (B, 3, 3), translation (B, 2), log_scale (B,),
    coefficients (B, K)."""

    rotation: torch.Tensor
    translation: torch.Tensor
    log_scale: torch.Tensor
    coefficients: torch.Tensor


def select(mask: torch.Tensor, a: State, b: State) -> State:
    """Per sample, ``a`` where ``mask`` (B,) else ``b``."""
    return State(
        *(
            torch.where(mask.view(-1, *([1] * (x.ndim - 1))), x, y)
            for x, y in zip(a, b, strict=True)
        )
    )


def shape_points(state: State, data: Correspondences) -> torch.Tensor:
    """(B, N, 3) object-frame points ``T + B c``."""
    return data.deform(state.coefficients)


def project(state: State, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotated points Y (B, N, 3) and projections (B, N, 2)."""
    rotated = points @ state.rotation.transpose(-1, -2)
    scale = state.log_scale.exp()
    return rotated, scale[:, None, None] * rotated[..., :2] + state.translation[:, None, :]


class Linearisation(NamedTuple):
    """The objective at a state and its Gauss-Newton model (halved: l/2's derivatives)."""

    cost: torch.Tensor  # (B,)
    hessian: torch.Tensor  # (B, D, D) Gauss-Newton, J^T V J + gamma on the c block
    gradient: torch.Tensor  # (B, D) minus the half-gradient: J^T V r - gamma c
    rotated: torch.Tensor  # (B, N, 3) R X
    residual: torch.Tensor  # (B, N, 2)
    jacobian: torch.Tensor  # (B, D, N, 2) of the projections, parameters first
    rotated_basis: torch.Tensor  # (B, K, N, 3) R B


def jacobian(state: State, rotated: torch.Tensor, rotated_basis: torch.Tensor) -> torch.Tensor:
    """(B, D, N, 2) Jacobian of the projections in the local coordinates, parameters first so
    that ``J^T V J`` is one batched matrix product without copies."""
    s = state.log_scale.exp()
    sY = s[:, None, None] * rotated
    x, y, z = sY.unbind(-1)  # (B, N) each
    batch, n = x.shape
    k = rotated_basis.shape[1]
    J = rotated.new_zeros(batch, 6 + k, n, 2)
    J[:, 0, :, 1] = -z  # omega_x
    J[:, 1, :, 0] = z  # omega_y
    J[:, 2, :, 0] = -y  # omega_z
    J[:, 2, :, 1] = x
    J[:, 3, :, 0] = 1.0  # t_x
    J[:, 4, :, 1] = 1.0  # t_y
    J[:, 5] = sY[..., :2]  # log-scale
    if k:
        J[:, 6:] = s[:, None, None, None] * rotated_basis[..., :2]
    return J


def linearise(state: State, data: Correspondences) -> Linearisation:
    points = shape_points(state, data)
    rotated, projected = project(state, points)
    r = data.points2d - projected
    W = data.rotate_basis(state.rotation)
    J = jacobian(state, rotated, W)
    batch, d, n = J.shape[:3]
    flat = J.reshape(batch, d, 2 * n)
    weighted = (J * data.visibility[:, None, :, None]).reshape(batch, d, 2 * n)
    hessian = weighted @ flat.transpose(-1, -2)
    gradient = (weighted @ r.reshape(batch, 2 * n, 1)).squeeze(-1)
    value = data.objective(projected, state.coefficients)
    if data.num_modes:
        gamma = data.ridge_weight
        diag = hessian.diagonal(dim1=-2, dim2=-1)
        diag[:, 6:] += gamma
        ridge = gamma * state.coefficients
        gradient = gradient - torch.cat((torch.zeros_like(gradient[:, :6]), ridge), -1)
    return Linearisation(value, hessian, gradient, rotated, r, J, W)


def exact_hessian(state: State, data: Correspondences, lin: Linearisation) -> torch.Tensor:
    """(B, D, D) the true Hessian of l/2 in the local coordinates (Gauss-Newton plus the
    second-order terms of the residuals), used by the implicit backward."""
    s = state.log_scale.exp()
    v = data.visibility
    rho = torch.cat((lin.residual, torch.zeros_like(lin.residual[..., :1])), -1)
    rho = (v * s[:, None])[..., None] * rho  # (B, N, 3)
    Y = lin.rotated
    data_grad = lin.gradient  # J^T V r, the data part: add back the ridge term
    if data.num_modes:
        gamma = data.ridge_weight
        ridge = torch.cat((torch.zeros_like(data_grad[:, :6]), gamma * state.coefficients), -1)
        data_grad = data_grad + ridge
    H = lin.hessian.clone()
    outer = torch.einsum("bni,bnj->bij", Y, rho)
    dot = (rho * Y).sum((-1, -2))
    eye = torch.eye(3, dtype=Y.dtype, device=Y.device)
    H[:, :3, :3] -= 0.5 * (outer + outer.transpose(-1, -2)) - dot[:, None, None] * eye
    H[:, :3, 5] -= data_grad[:, :3]
    H[:, 5, :3] -= data_grad[:, :3]
    H[:, 5, 5] -= data_grad[:, 5]
    if data.num_modes:
        H[:, 5, 6:] -= data_grad[:, 6:]
        H[:, 6:, 5] -= data_grad[:, 6:]
        # sum_i (R B_ik) x rho_i, from M_kab = sum_i W_ika rho_ib.
        M = torch.einsum("bkna,bnc->bkac", lin.rotated_basis, rho)
        cross = torch.stack(
            (
                M[..., 1, 2] - M[..., 2, 1],
                M[..., 2, 0] - M[..., 0, 2],
                M[..., 0, 1] - M[..., 1, 0],
            ),
            dim=-1,
        )  # (B, K, 3)
        H[:, :3, 6:] -= cross.transpose(-1, -2)
        H[:, 6:, :3] -= cross
    return H


def half_gradient(state: State, data: Correspondences) -> torch.Tensor:
    """(B, D) the gradient of l/2 in the local coordinates, differentiable in ``data`` and in
    the state's tensors (the implicit backward differentiates it with respect to the data)."""
    rotated, projected = project(state, shape_points(state, data))
    r = data.points2d - projected
    J = jacobian(state, rotated, data.rotate_basis(state.rotation))
    batch, d, n = J.shape[:3]
    weighted = (J * data.visibility[:, None, :, None]).reshape(batch, d, 2 * n)
    g = -(weighted @ r.reshape(batch, 2 * n, 1)).squeeze(-1)
    if data.num_modes:
        gamma = data.ridge_weight
        g = g + torch.cat((torch.zeros_like(g[:, :6]), gamma * state.coefficients), -1)
    return g


def retract(state: State, delta: torch.Tensor, free: torch.Tensor) -> State:
    """Move ``state`` by the local step ``delta`` (B, D_free) in the free coordinates."""
    full = delta.new_zeros(delta.shape[0], free.shape[0])
    full[:, free] = delta
    rotation = so3_exp(full[:, :3]) @ state.rotation
    return State(
        rotation,
        state.translation + full[:, 3:5],
        state.log_scale + full[:, 5],
        state.coefficients + full[:, 6:],
    )


def restrict(matrix: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """The free rows (and columns, for (B, D, D)) of a (B, D) or (B, D, D) tensor."""
    if free.all():
        return matrix
    if matrix.ndim == 2:
        return matrix[:, free]
    return matrix[:, free][:, :, free]


class Solution(NamedTuple):
    state: State
    cost: torch.Tensor  # (B,)
    converged: torch.Tensor  # (B,) bool: the stopping test passed
    iterations: torch.Tensor  # (B,) int64
    hessian: torch.Tensor  # (B, D_free, D_free) Gauss-Newton model at the solution
    exact_hessian: torch.Tensor  # (B, D_free, D_free) exact Hessian there (implicit backward)


def default_tolerance(dtype: torch.dtype) -> float:
    """Relative predicted decrease below which the solve stops: ``10 eps`` of the dtype. The
    step that meets it is still taken, and the iteration converges quadratically there, so the
    returned state is accurate to rounding, which the implicit gradient needs."""
    return 10 * torch.finfo(dtype).eps


def levenberg_marquardt(
    state: State,
    data: Correspondences,
    free: torch.Tensor,
    *,
    max_iters: int,
    tol: float,
) -> Solution:
    """Minimise l per sample by damped Newton / Levenberg-Marquardt from ``state`` (no graph).

    Each iteration solves the damped system with the exact Hessian where that is positive
    definite (quadratic convergence even with large residuals, where Gauss-Newton is only
    linear) and with the Gauss-Newton matrix elsewhere; damping is per sample (``mu`` times
    the diagonal, plus a floor so that an all-zero model stays solvable). A sample stops when
    its Newton decrement ``b^T H^-1 b`` (undamped, so independent of ``mu``) falls below
    ``tol`` times its cost plus the rounding floor of an exact fit; that last step is taken
    undamped, and a step is kept if it lowers the cost or leaves it unchanged to rounding
    while lowering the gradient (or being the last), so the final digits are still gained.
    The state of a stopped sample is frozen.
    """
    batch = data.points2d.shape[0]
    dtype, device = data.points2d.dtype, data.points2d.device
    eps = torch.finfo(dtype).eps
    spread = (data.visibility * (data.points2d**2).sum(-1)).sum(-1)
    # The cost of an exact fit is not zero but rounding: residuals carry an absolute error of a
    # few eps times the points' size.
    exact_fit = (eps * 100) ** 2 * (spread + 1e-30)
    lin = linearise(state, data)
    mu = torch.full((batch,), 1e-4, dtype=dtype, device=device)
    done = torch.zeros(batch, dtype=torch.bool, device=device)
    iterations = torch.zeros(batch, dtype=torch.int64, device=device)
    for _ in range(max_iters):
        gauss_newton = restrict(lin.hessian, free)
        newton = restrict(exact_hessian(state, data, lin), free)
        b = restrict(lin.gradient, free)
        diag = gauss_newton.diagonal(dim1=-2, dim2=-1)
        floor = eps * diag.amax(-1, keepdim=True) + torch.finfo(dtype).tiny ** 0.5
        eye_floor = torch.diag_embed(floor.expand_as(diag))
        # Stopping test on the undamped model (the Newton decrement b^T H^-1 b, with the
        # Gauss-Newton matrix where the Hessian is not positive definite): independent of mu.
        L_newton, info_newton = torch.linalg.cholesky_ex(newton)
        L_gn, info_gn = torch.linalg.cholesky_ex(gauss_newton + eye_floor)
        use_newton = info_newton == 0
        L_plain = torch.where(use_newton[:, None, None], L_newton, L_gn)
        plain = torch.cholesky_solve(b.unsqueeze(-1), L_plain).squeeze(-1)
        decrement = (plain * b).sum(-1)
        small = (decrement <= tol * lin.cost + exact_fit) & ((info_newton == 0) | (info_gn == 0))
        # The step: damped Newton where the damped Hessian is positive definite, else damped
        # Gauss-Newton; undamped once converged, since damping would leave a fraction of the
        # remaining error that the implicit gradient must not see.
        damping = torch.diag_embed(mu[:, None] * (diag + floor))
        L_dn, info_dn = torch.linalg.cholesky_ex(newton + damping)
        L_dg, info_dg = torch.linalg.cholesky_ex(gauss_newton + damping)
        damped_newton = (info_dn == 0)[:, None, None]
        L = torch.where(damped_newton, L_dn, L_dg)
        info = torch.where(damped_newton[:, 0, 0], info_dn, info_dg)
        delta = torch.cholesky_solve(b.unsqueeze(-1), L).squeeze(-1)
        delta = torch.where(small[:, None], plain, delta)
        trial = retract(state, delta, free)
        trial_lin = linearise(trial, data)
        ok = (info == 0) & torch.isfinite(trial_lin.cost) & torch.isfinite(delta).all(-1)
        # Rounding of the cost: each residual carries an absolute error of a few eps times the
        # points' size, so the cost is uncertain by about eps * sqrt(cost * spread).
        rounding = 64 * eps * lin.cost + 16 * eps * (lin.cost * spread).sqrt() + exact_fit
        within_rounding = trial_lin.cost - lin.cost <= rounding
        lower_gradient = restrict(trial_lin.gradient, free).norm(dim=-1) < b.norm(dim=-1)
        better = (trial_lin.cost <= lin.cost) | (within_rounding & (lower_gradient | small))
        accept = ok & better & ~done
        if bool(accept.all()):  # the common case: no per-sample selection of large tensors
            state, lin = trial, trial_lin
        elif bool(accept.any()):
            state = select(accept, trial, state)
            lin = Linearisation(
                *(select_any(accept, x, y) for x, y in zip(trial_lin, lin, strict=True))
            )
        mu = torch.where(accept, (mu / 10).clamp(min=1e-15), (mu * 4).clamp(max=1e12))
        iterations = iterations + (~done).long()
        done = done | small | ~torch.isfinite(lin.cost)
        if bool(done.all()):
            break
    hessian = restrict(lin.hessian, free)
    exact = restrict(exact_hessian(state, data, lin), free)
    converged = done & torch.isfinite(lin.cost)
    return Solution(state, lin.cost, converged, iterations, hessian, exact)


def select_any(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.view(-1, *([1] * (a.ndim - 1))), a, b)


def closed_form_pose(
    points2d: torch.Tensor, points3d: torch.Tensor, weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""The weighted affine-camera fit, projected onto scaled rotations.

    Fits :math:`u \approx A X + b` (A 2x3) by weighted least squares, then takes the nearest
    scaled matrix with orthonormal rows, :math:`A = U \Sigma V^\top \mapsto
    \tfrac{\sigma_1 + \sigma_2}{2}\, U V^\top`, and completes the rotation with the cross product
    of its rows. Exact on noise-free rigid data with non-coplanar points.

    Returns:
        rotation (B, 3, 3), translation (B, 2), scale (B,) (at least ``eps``).
    """
    w = weights
    total = w.sum(-1).clamp(min=torch.finfo(w.dtype).tiny)
    mean3 = (w[..., None] * points3d).sum(1) / total[:, None]
    mean2 = (w[..., None] * points2d).sum(1) / total[:, None]
    X = points3d - mean3[:, None]
    u = points2d - mean2[:, None]
    cov = torch.einsum("bn,bni,bnj->bij", w, X, X)
    cross = torch.einsum("bn,bni,bnj->bij", w, u, X)  # (B, 2, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    ridge = torch.finfo(w.dtype).eps * cov.diagonal(dim1=-2, dim2=-1).sum(-1) + 1e-30
    A = torch.linalg.solve(cov + ridge[:, None, None] * eye, cross.transpose(-1, -2))
    A = A.transpose(-1, -2)  # (B, 2, 3)
    rotation, scale = affine_to_weak_perspective(A)
    scale = scale.clamp(min=torch.finfo(w.dtype).eps)
    translation = mean2 - scale[:, None] * (rotation[:, :2] @ mean3[..., None]).squeeze(-1)
    return rotation, translation, scale
