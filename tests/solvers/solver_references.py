r"""Independent references for the solver tests (and peers for the benchmarks).

None of these import ``ttp.solvers``: they restate the objective of docs/solvers.rst,

.. math::
    l(R, t, s, c) = \sum_i v_i \| u_i - (s\,(R (T_i + B_i c))_{xy} + t) \|^2 + \gamma \|c\|^2,

in numpy (for scipy) and in plain torch (for autograd).

- :func:`objective_numpy` / :func:`objective_torch`: l itself.
- :func:`fixed_similarity_numpy`: the paper's fixed camera centre and scale for ``scale="std"``
  (visibility-weighted mean of u and the pooled standard deviation of its coordinates).
- :func:`scipy_multistart`: ``scipy.optimize.least_squares`` on the same objective, rotation by
  axis-angle and scale by its log, from many random starts; the best cost found.
- :func:`ridge_lstsq`: the ridge coefficients from numpy's ``lstsq`` on the stacked system.
- :func:`local_half_gradient`: the gradient of l/2 in the solver's local coordinates, by
  autograd (differentiable in the data, for the implicit backward's vector-Jacobian product).
- :func:`unrolled_newton`: a plain differentiable Newton iteration in torch (autograd Hessian,
  ``matrix_exp`` retraction), whose gradient the implicit backward must match.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.optimize
import torch
from scipy.spatial.transform import Rotation


def _np(x: torch.Tensor | None) -> np.ndarray | None:
    return None if x is None else x.detach().cpu().to(torch.float64).numpy()


def fixed_similarity_numpy(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, float]:
    """One sample's ``(t (2,), s)`` of the paper: the v-weighted mean of u (N, 2) and
    ``sqrt(sum_i v_i |u_i - mean|^2 / (2 sum_i v_i))``."""
    mean = (v[:, None] * u).sum(0) / v.sum()
    var = (v * ((u - mean) ** 2).sum(-1)).sum() / (2 * v.sum())
    return mean, float(np.sqrt(var))


def residuals_numpy(
    rotvec: np.ndarray,
    t: np.ndarray,
    s: float,
    c: np.ndarray,
    u: np.ndarray,
    T: np.ndarray,
    B: np.ndarray,
    v: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """The 2N + K residuals whose squared norm is l (one sample; B may have K = 0)."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    X = T + np.einsum("knd,k->nd", B, c)
    projected = s * (X @ R.T)[:, :2] + t
    r = np.sqrt(v)[:, None] * (u - projected)
    return np.concatenate((r.ravel(), np.sqrt(gamma) * c))


def objective_numpy(R, t, s, c, u, T, B, v, gamma) -> float:
    """l for one sample from a rotation matrix (3, 3)."""
    rotvec = Rotation.from_matrix(R).as_rotvec()
    r = residuals_numpy(rotvec, t, s, c, u, T, B, v, gamma)
    return float(r @ r)


class ReferenceSolution(NamedTuple):
    cost: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (2,)
    scale: float
    coefficients: np.ndarray  # (K,)
    costs: np.ndarray  # (starts,) the cost reached from each start


def scipy_multistart(
    u: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor | None,
    visibility: torch.Tensor | None,
    gamma: float,
    *,
    scale_mode: str = "joint",
    starts: int = 20,
    seed: int = 0,
) -> ReferenceSolution:
    """The best of ``starts`` runs of ``scipy.optimize.least_squares`` (trust region, 2-point
    Jacobian, tolerances 1e-15) on one sample: u (N, 2), template (N, 3), basis (K, N, 3) or
    None, visibility (N,) or None. Starts: uniformly random rotations, translation at the
    weighted mean of u, scale at the paper's std times a log-uniform factor in [1/2, 2],
    coefficients ~ N(0, 1) (zero for the first start). With ``scale_mode="std"``, t and s are
    held at the paper's values and only rotation and coefficients are solved."""
    u_, T = _np(u), _np(template)
    n = T.shape[0]
    B = np.zeros((0, n, 3)) if basis is None else _np(basis)
    v = np.ones(n) if visibility is None else _np(visibility)
    k = B.shape[0]
    mean, std = fixed_similarity_numpy(u_, v)
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(starts, random_state=rng).as_rotvec()

    def unpack(x):
        if scale_mode == "std":
            return x[:3], mean, std, x[3:]
        return x[:3], x[3:5], np.exp(x[5]), x[6:]

    def fun(x):
        rotvec, t, s, c = unpack(x)
        return residuals_numpy(rotvec, t, s, c, u_, T, B, v, gamma)

    best, costs = None, []
    for i in range(starts):
        c0 = np.zeros(k) if i == 0 else rng.standard_normal(k)
        log_s0 = np.log(std) + rng.uniform(-np.log(2), np.log(2))
        if scale_mode == "std":
            x0 = np.concatenate((rotations[i], c0))
        else:
            x0 = np.concatenate((rotations[i], mean, [log_s0], c0))
        res = scipy.optimize.least_squares(fun, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        cost = float(res.fun @ res.fun)
        costs.append(cost)
        if best is None or cost < best[0]:
            best = (cost, res.x)
    rotvec, t, s, c = unpack(best[1])
    return ReferenceSolution(
        best[0], Rotation.from_rotvec(rotvec).as_matrix(), np.asarray(t), s, c, np.array(costs)
    )


def ridge_lstsq(
    u: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor,
    rotation: torch.Tensor,
    translation: torch.Tensor,
    scale: torch.Tensor,
    visibility: torch.Tensor | None,
    gamma: float,
) -> np.ndarray:
    r"""(B, K) the ridge coefficients by ``np.linalg.lstsq`` of the stacked system
    :math:`[\sqrt{v} M; \sqrt{\gamma} I] c = [\sqrt{v} r_0; 0]` (no normal equations), with
    :math:`M_i = s (R B_i)_{xy}` and :math:`r_{0,i} = u_i - t - s (R T_i)_{xy}`. Template and
    basis may be unbatched or batched."""
    u_, R, t, s = _np(u), _np(rotation), _np(translation), _np(scale)
    batch, n, _ = u_.shape
    T, Bs = _np(template), _np(basis)
    T = np.broadcast_to(T, (batch, n, 3)) if T.ndim == 2 else T
    Bs = np.broadcast_to(Bs, (batch, *Bs.shape)) if Bs.ndim == 3 else Bs
    v = np.ones((batch, n)) if visibility is None else _np(visibility)
    k = Bs.shape[1]
    out = np.zeros((batch, k))
    for b in range(batch):
        M = s[b] * np.einsum("ij,knj->nik", R[b], Bs[b])[:, :2]  # (N, 2, K)
        r0 = u_[b] - t[b] - s[b] * (T[b] @ R[b].T)[:, :2]
        w = np.sqrt(v[b])[:, None, None]
        A = np.concatenate(((w * M).reshape(2 * n, k), np.sqrt(gamma) * np.eye(k)))
        y = np.concatenate(((w[..., 0] * r0).ravel(), np.zeros(k)))
        out[b] = np.linalg.lstsq(A, y, rcond=None)[0]
    return out


def objective_torch(
    rotation: torch.Tensor,
    translation: torch.Tensor,
    scale: torch.Tensor,
    coefficients: torch.Tensor,
    u: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor | None,
    visibility: torch.Tensor | None,
    gamma: float | torch.Tensor,
) -> torch.Tensor:
    """(B,) l, batched, in plain differentiable torch (template (N, 3) or (B, N, 3), basis
    (K, N, 3), (B, K, N, 3) or None)."""
    X = template.expand(u.shape[0], *template.shape[-2:])
    if basis is not None and basis.shape[-3] > 0:
        eq = "knd,bk->bnd" if basis.ndim == 3 else "bknd,bk->bnd"
        X = X + torch.einsum(eq, basis, coefficients)
    projected = scale[:, None, None] * (X @ rotation.transpose(-1, -2))[..., :2]
    r = u - projected - translation[:, None]
    v = torch.ones_like(u[..., 0]) if visibility is None else visibility
    return (v * (r * r).sum(-1)).sum(-1) + gamma * (coefficients * coefficients).sum(-1)


def local_half_gradient(
    rotation: torch.Tensor,
    translation: torch.Tensor,
    scale: torch.Tensor,
    coefficients: torch.Tensor,
    *data: object,
) -> torch.Tensor:
    """(B, 6 + K) the gradient of l/2 in the local coordinates (omega, dt, d log s, dc) at 0,
    by autograd through :func:`objective_torch` (rotation ``(I + hat(omega)) R``, exact to
    first order), itself differentiable in every input (``create_graph``). ``data``: the
    arguments of :func:`objective_torch` after the coefficients (u, template, basis,
    visibility, gamma)."""
    batch, k = coefficients.shape
    delta = rotation.new_zeros(batch, 6 + k, requires_grad=True)
    rotated = (torch.eye(3, dtype=rotation.dtype) + _hat(delta[:, :3])) @ rotation
    value = objective_torch(
        rotated,
        translation + delta[:, 3:5],
        scale * delta[:, 5].exp(),
        coefficients + delta[:, 6:],
        *data,
    )
    (g,) = torch.autograd.grad(0.5 * value.sum(), delta, create_graph=True)
    return g


def fixed_similarity_torch(
    u: torch.Tensor, visibility: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2), (B,): the paper's fixed translation and scale, differentiable."""
    v = torch.ones_like(u[..., 0]) if visibility is None else visibility
    mean = (v[..., None] * u).sum(1) / v.sum(-1, keepdim=True)
    var = (v * ((u - mean[:, None]) ** 2).sum(-1)).sum(-1) / (2 * v.sum(-1))
    return mean, var.sqrt()


def _hat(w: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w.unbind(-1)
    return torch.stack(
        (
            torch.stack((zero, -z, y), -1),
            torch.stack((z, zero, -x), -1),
            torch.stack((-y, x, zero), -1),
        ),
        -2,
    )


def unrolled_newton(
    start: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    u: torch.Tensor,
    template: torch.Tensor,
    basis: torch.Tensor | None,
    visibility: torch.Tensor | None,
    gamma: float | torch.Tensor,
    *,
    steps: int,
    scale_mode: str = "joint",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""``steps`` undamped Newton steps on l from ``start = (R, t, s, c)``, differentiable in the
    data by plain autograd (the graph runs through every step).

    Local coordinates :math:`(\omega, \delta t, \delta\sigma, \delta c)`, retraction
    :math:`R \leftarrow \operatorname{matrix\_exp}(\hat\omega) R`, :math:`s \leftarrow s
    e^{\delta\sigma}`; gradient and Hessian of l in them by ``torch.autograd`` with
    ``create_graph=True``. With ``scale_mode="std"`` t and s are the paper's fixed values (of the
    data, so differentiable) and only :math:`(\omega, \delta c)` are solved.

    Returns:
        rotation (B, 3, 3), translation (B, 2), scale (B,), coefficients (B, K).
    """
    R, t, s, c = start
    batch, k = u.shape[0], c.shape[-1]
    if scale_mode == "std":
        t, s = fixed_similarity_torch(u, visibility)
    free_pose = scale_mode == "joint"
    dim = (6 if free_pose else 3) + k

    def local_cost(delta: torch.Tensor, R, t, s, c) -> torch.Tensor:
        # Evaluated at delta = 0 only, for its gradient and Hessian: exp(W) = I + W + W^2 / 2
        # to second order, which is all they see (and cheaper to differentiate twice).
        W = _hat(delta[:, :3])
        eye = torch.eye(3, dtype=W.dtype, device=W.device)
        R2, t2, s2, c2 = retract(delta, R, t, s, c, rotation=eye + W + 0.5 * W @ W)
        return objective_torch(R2, t2, s2, c2, u, template, basis, visibility, gamma).sum()

    def retract(delta, R, t, s, c, rotation=None):
        if rotation is None:
            rotation = torch.linalg.matrix_exp(_hat(delta[:, :3]))
        R2 = rotation @ R
        if free_pose:
            t2, s2, c2 = t + delta[:, 3:5], s * torch.exp(delta[:, 5]), c + delta[:, 6:]
        else:
            t2, s2, c2 = t, s, c + delta[:, 3:]
        return R2, t2, s2, c2

    for _ in range(steps):
        delta = torch.zeros(batch, dim, dtype=u.dtype, device=u.device, requires_grad=True)
        f = local_cost(delta, R, t, s, c)
        (g,) = torch.autograd.grad(f, delta, create_graph=True)
        rows = [torch.autograd.grad(g[:, j].sum(), delta, create_graph=True)[0] for j in range(dim)]
        H = torch.stack(rows, dim=1)  # (B, D, D); samples are independent
        step = -torch.linalg.solve(H, g.unsqueeze(-1)).squeeze(-1)
        R, t, s, c = retract(step, R, t, s, c)
    return R, t, s, c
