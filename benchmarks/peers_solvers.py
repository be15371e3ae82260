r"""Peer implementations of the pose-and-deformation solve, for ``bench_solvers.py``.

Both minimise, per sample, :math:`l(R, t, s, c) = \sum_i v_i \|u_i - (s (R (T_i + B_i c))_{xy} +
t)\|^2 + \gamma \|c\|^2` (or, for the original approach, the part of it that it solves) and are
differentiable with respect to ``points2d``, ``template`` and ``basis``. They take ``u`` (B, N, 2),
``v`` (B, N), ``T`` (N, 3), ``basis`` (K, N, 3), a float ``gamma`` and an initial rotation
(B, 3, 3), and return ``(rotation (B, 3, 3), translation (B, 2), scale (B,), coefficients (B,
K))``. Neither imports ``ttp``.

- :func:`original_ttp_solve`: a re-implementation of the ORIGINAL TTP layer (the approach ``ttp``
  replaces): 4 alternations of a pose solve by one batch-wide ``torch.optim.LBFGS`` over
  axis-angle and translation (scale and centre fixed to the std and mean of ``u``) and a ridge
  solve through ``torch.inverse``; the pose solve's backward is implicit, with the pose Hessian
  built by double backward, NaNs zeroed and the gradient clamped.
- :func:`theseus_autodiff_solve`: a straightforward theseus-ai Levenberg-Marquardt with an
  ``AutoDiffCostFunction`` over ``th.SO3`` / ``th.Vector`` variables and
  ``backward_mode="implicit"``, solving all of (R, t, log s, c) jointly.
"""

from __future__ import annotations

import math
import time

import torch

# ------------------------------------------------------------------------------------------------
# (a) the original TTP approach


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) Rodrigues' formula, twice differentiable (Taylor series near angle 0)."""
    theta2 = (axis_angle * axis_angle).sum(-1)
    small = theta2 < 1e-6
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / safe2)
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), -1).reshape(*x.shape, 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_axis_angle(rotation: torch.Tensor) -> torch.Tensor:
    """(B, 3) axis-angle of rotations (no gradient needed: used for the initial values)."""
    cos = ((rotation.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    theta = torch.acos(cos)
    w = torch.stack(
        (
            rotation[..., 2, 1] - rotation[..., 1, 2],
            rotation[..., 0, 2] - rotation[..., 2, 0],
            rotation[..., 1, 0] - rotation[..., 0, 1],
        ),
        -1,
    )
    sin = torch.sin(theta)
    near_pi = sin < 1e-4
    factor = torch.where(near_pi, torch.ones_like(theta), theta / (2 * sin.clamp(min=1e-12)))
    out = w * factor[..., None]
    if bool(near_pi.any()):  # the axis from the largest column of R + I (angle about pi)
        sym = (rotation + rotation.transpose(-1, -2)) / 2 + torch.eye(3, dtype=rotation.dtype)
        col = sym.diagonal(dim1=-2, dim2=-1).argmax(-1)
        axis = sym.gather(-1, col[..., None, None].expand(*col.shape, 3, 1))[..., 0]
        axis = axis / axis.norm(dim=-1, keepdim=True)
        out = torch.where(near_pi[..., None], axis * theta[..., None], out)
    return out


def _pose_objective(
    axis_angle: torch.Tensor,
    offset: torch.Tensor,
    u: torch.Tensor,
    weight: torch.Tensor,
    points: torch.Tensor,
    scale: torch.Tensor,
    centre: torch.Tensor,
) -> torch.Tensor:
    """(B,) ``sum_i w_i ||u_i - (s (R X_i)_xy + centre + offset)||^2``."""
    R = axis_angle_to_matrix(axis_angle)
    projected = scale[:, None, None] * (points @ R.transpose(-1, -2))[..., :2]
    r = u - projected - (centre + offset)[:, None]
    return (weight * (r * r).sum(-1)).sum(-1)


class OriginalPoseSolve(torch.autograd.Function):
    """The original pose layer: LBFGS forward, double-backward-Hessian implicit backward.

    Inputs: ``u`` (B, N, 2), ``weight`` (B, N), ``points`` (B, N, 3) (no gradient: the original
    passes no gradient to the 3D points through the pose), ``scale`` (B,), ``centre`` (B, 2),
    the initial ``axis_angle`` (B, 3) and ``offset`` (B, 2), ``max_iter``, ``clip``. Outputs
    the solved ``axis_angle`` and translation ``offset`` (about ``centre``).
    """

    @staticmethod
    def forward(ctx, u, weight, points, scale, centre, axis_angle, offset, max_iter, clip):
        u_, w_, X_, s_, m_ = (x.detach() for x in (u, weight, points, scale, centre))
        with torch.enable_grad():
            aa = axis_angle.detach().clone().requires_grad_(True)
            t = offset.detach().clone().requires_grad_(True)
            optimizer = torch.optim.LBFGS([aa, t], max_iter=max_iter, line_search_fn="strong_wolfe")

            def closure():
                optimizer.zero_grad()
                loss = _pose_objective(aa, t, u_, w_, X_, s_, m_).mean()  # batch-mean loss
                loss.backward()
                return loss

            optimizer.step(closure)
        aa, t = aa.detach(), t.detach()
        ctx.clip = clip
        ctx.save_for_backward(u_, w_, X_, s_, m_, aa, t)
        return aa.clone(), t.clone()

    @staticmethod
    def backward(ctx, grad_aa, grad_t):
        u, w, X, s, m, aa, t = ctx.saved_tensors
        needs_u, _, _, needs_s, needs_m = ctx.needs_input_grad[:5]
        with torch.enable_grad():
            theta = torch.cat((aa, t), -1).requires_grad_(True)
            u_ = u.clone().requires_grad_(True)
            s_ = s.clone().requires_grad_(True)
            m_ = m.clone().requires_grad_(True)
            f = _pose_objective(theta[:, :3], theta[:, 3:], u_, w, X, s_, m_).sum()
            (g,) = torch.autograd.grad(f, theta, create_graph=True)  # (B, 5)
            # one double-backward pass per pose dimension (samples are independent)
            H = torch.stack(
                [
                    torch.autograd.grad(g[:, i].sum(), theta, retain_graph=True)[0]
                    for i in range(theta.shape[-1])
                ],
                dim=1,
            )  # (B, 5, 5)
            lam = (torch.inverse(H) @ torch.cat((grad_aa, grad_t), -1)[..., None])[..., 0]
            grads = torch.autograd.grad(g, (u_, s_, m_), grad_outputs=-lam.detach())
        clip = ctx.clip
        grads = [torch.nan_to_num(x, nan=0.0).clamp(-clip, clip) for x in grads]
        gu, gs, gm = grads
        return (
            gu if needs_u else None,
            None,
            None,
            gs if needs_s else None,
            gm if needs_m else None,
            None,
            None,
            None,
            None,
        )


def inverse_ridge(
    u: torch.Tensor,
    weight: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor,
    gamma: float,
    rotation: torch.Tensor,
    translation: torch.Tensor,
    scale: torch.Tensor,
) -> torch.Tensor:
    """(B, K) the ridge coefficients for a fixed camera, through ``torch.inverse``."""
    Rt = rotation.transpose(-1, -2)
    M = scale[:, None, None, None] * (basis[None] @ Rt[:, None])[..., :2]  # (B, K, N, 2)
    r0 = u - translation[:, None] - scale[:, None, None] * (template @ Rt)[..., :2]
    normal = torch.einsum("bn,bkni,blni->bkl", weight, M, M)
    rhs = torch.einsum("bn,bkni,bni->bk", weight, M, r0)
    eye = torch.eye(basis.shape[0], dtype=u.dtype, device=u.device)
    return (torch.inverse(normal + gamma * eye) @ rhs[..., None])[..., 0]


def original_ttp_solve(
    u: torch.Tensor,
    visibility: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor,
    gamma: float,
    initial_rotation: torch.Tensor,
    *,
    alternations: int = 4,
    max_iter: int = 100,
    clip: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ORIGINAL TTP layer: ``alternations`` rounds of (LBFGS pose solve, ridge solve).

    The camera centre and scale are fixed to the mean and the (pooled) standard deviation of
    ``u`` and are not optimised; the pose solve (one LBFGS over the whole batch, batch-mean loss,
    ``max_iter`` iterations, strong Wolfe line search) optimises axis-angle and a translation
    about the centre, starting from ``initial_rotation`` and then from the previous round; the
    weights are the squared visibilities; c starts at 0. Gradients reach ``template`` and
    ``basis`` only through the ridge solves.
    """
    weight = visibility * visibility
    centre = u.mean(1)
    scale = (u - centre[:, None]).pow(2).mean((1, 2)).sqrt()
    aa = matrix_to_axis_angle(initial_rotation.detach())
    offset = torch.zeros_like(centre)
    c = u.new_zeros(u.shape[0], basis.shape[0])
    for _ in range(alternations):
        points = (template + torch.einsum("knd,bk->bnd", basis, c)).detach()
        aa, offset = OriginalPoseSolve.apply(
            u, weight, points, scale, centre, aa, offset, max_iter, clip
        )
        R = axis_angle_to_matrix(aa)
        c = inverse_ridge(u, weight, template, basis, gamma, R, centre + offset, scale)
    return axis_angle_to_matrix(aa), centre + offset, scale, c


# ------------------------------------------------------------------------------------------------
# (b) a straightforward Theseus Levenberg-Marquardt with an AutoDiffCostFunction


class RoundTimeout(RuntimeError):
    """A Theseus solve ran past its deadline (``iterations`` done in ``elapsed`` seconds)."""

    def __init__(self, iterations: int, elapsed: float) -> None:
        super().__init__(f"stopped after {iterations} LM iterations, {elapsed:.1f} s")
        self.iterations = iterations
        self.elapsed = elapsed


class TheseusAutoDiffSolver:
    """A ``th.TheseusLayer`` over ``th.SO3`` rotation and ``th.Vector`` translation, log-scale
    and coefficients, one ``th.AutoDiffCostFunction`` with residual ``sqrt(v) (u - projection)``
    and ``sqrt(gamma) c`` stacked, solved by ``th.LevenbergMarquardt`` for ``max_iterations``
    iterations and differentiated with ``backward_mode="implicit"``.

    ``adaptive_damping=True``: with the default fixed damping (1e-3) LM diverges from a random
    start on some samples (the log-scale runs off and the final Gauss-Newton step fails).

    Built once per problem size (as a user would), then called on new inputs.
    """

    def __init__(
        self,
        batch: int,
        num_points: int,
        num_modes: int,
        gamma: float,
        *,
        dtype: torch.dtype = torch.float32,
        max_iterations: int = 50,
    ) -> None:
        import theseus as th

        self.th = th
        b, n, k = batch, num_points, num_modes
        root_gamma = math.sqrt(gamma)
        rotation = th.SO3(tensor=torch.eye(3, dtype=dtype).expand(b, 3, 3).clone(), name="R")
        translation = th.Vector(2, name="t", dtype=dtype)
        log_scale = th.Vector(1, name="log_s", dtype=dtype)
        coefficients = th.Vector(k, name="c", dtype=dtype)
        aux = [
            th.Variable(torch.zeros(b, n, 2, dtype=dtype), name="u"),
            th.Variable(torch.ones(b, n, dtype=dtype), name="root_v"),
            th.Variable(torch.zeros(1, n, 3, dtype=dtype), name="T"),
            th.Variable(torch.zeros(1, k, n, 3, dtype=dtype), name="basis"),
        ]

        def error(optim_vars, aux_vars):
            R, t, ls, c = (x.tensor for x in optim_vars)
            u, root_v, T, basis = (x.tensor for x in aux_vars)
            X = T + (c[:, None] @ basis.flatten(2)).reshape(c.shape[0], n, 3)
            Y = X @ R.transpose(-1, -2)
            projected = ls.exp()[:, :, None] * Y[..., :2] + t[:, None]
            r = root_v[..., None] * (u - projected)
            return torch.cat((r.reshape(r.shape[0], -1), root_gamma * c), -1)

        cost = th.AutoDiffCostFunction(
            [rotation, translation, log_scale, coefficients],
            error,
            2 * n + k,
            aux_vars=aux,
            name="reprojection",
        )
        objective = th.Objective(dtype=dtype)
        objective.add(cost)
        # zero tolerances: with adaptive damping a rejected step leaves the error unchanged,
        # which theseus' relative/absolute change test reads as convergence (freezing the sample)
        optimizer = th.LevenbergMarquardt(
            objective, max_iterations=max_iterations, abs_err_tolerance=0.0, rel_err_tolerance=0.0
        )
        self.layer = th.TheseusLayer(optimizer)

    def __call__(
        self,
        u: torch.Tensor,
        visibility: torch.Tensor,
        template: torch.Tensor,
        basis: torch.Tensor,
        initial_rotation: torch.Tensor,
        *,
        deadline_s: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Solve from ``initial_rotation``, the mean of ``u``, its std as scale and c = 0.

        Raises :class:`RoundTimeout` at the end of the first iteration that finishes more than
        ``deadline_s`` seconds after the call started.
        """
        start = time.perf_counter()

        def callback(optimizer, info, delta, iteration):
            elapsed = time.perf_counter() - start
            if deadline_s is not None and elapsed > deadline_s:
                raise RoundTimeout(iteration + 1, elapsed)

        centre = u.detach().mean(1)
        std = (u.detach() - centre[:, None]).pow(2).mean((1, 2)).sqrt()
        inputs = {
            "R": initial_rotation.detach(),
            "t": centre,
            "log_s": std.log()[:, None],
            "c": u.new_zeros(u.shape[0], basis.shape[0]),
            "u": u,
            "root_v": visibility.sqrt(),
            "T": template[None],
            "basis": basis[None],
        }
        solution, _ = self.layer.forward(
            inputs,
            optimizer_kwargs={
                "backward_mode": "implicit",
                "damping": 1e-3,
                "adaptive_damping": True,
                "track_best_solution": False,
                "verbose": False,
                "end_iter_callback": callback,
            },
        )
        return (
            solution["R"],
            solution["t"],
            solution["log_s"][:, 0].exp(),
            solution["c"],
        )
