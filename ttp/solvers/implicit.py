r"""The implicit-function backward of the weak-perspective solve.

At a minimiser :math:`\theta^*(\phi)` of :math:`l(\theta, \phi)` the gradient
:math:`g(\theta^*, \phi) = \nabla_\theta l / 2` vanishes, so by the implicit function theorem

.. math::
    \frac{\partial\theta^*}{\partial\phi} = -H^{-1}\,\frac{\partial g}{\partial\phi},
    \qquad H = \nabla^2_\theta\, l/2 \text{ at } \theta^* .

The backward therefore solves one (D x D) linear system per sample, :math:`H\lambda =
\partial L/\partial\theta^*`, and returns the vector-Jacobian product :math:`-\lambda^\top
\partial g/\partial\phi`, in closed form (``_weak_perspective.gradient_vjp``: products of small
matrices with the N points, no autograd graph).
:math:`H` is the exact Hessian (Gauss-Newton plus the residuals' second-order terms), so the
gradient is exact for noisy, non-zero-residual problems too, where a Gauss-Newton backward (as
in Theseus' implicit mode) is only approximate. No Hessian is built by double-backward, no
NaN is zeroed and no gradient is clipped.
"""

from __future__ import annotations

import torch

from ._inputs import Correspondences
from ._weak_perspective import State, expand_free, gradient_vjp, linearise, restrict


def _pseudo_solve(H: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Solve ``H x = g`` for symmetric ``H`` (B, D, D), dropping eigenvalues below
    ``eps^(3/4)`` of the largest, so that a singular (degenerate) problem gives a finite,
    minimum-norm answer."""
    e, V = torch.linalg.eigh(H)
    cutoff = torch.finfo(H.dtype).eps ** 0.75 * e.abs().amax(-1, keepdim=True)
    keep = e.abs() > cutoff
    inv = torch.where(keep, 1.0 / torch.where(keep, e, torch.ones_like(e)), torch.zeros_like(e))
    return (V @ (inv * (V.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(
        -1
    )


def rotation_gradient_to_local(grad_rotation: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    r"""(B, 3) the gradient with respect to the left perturbation :math:`\exp(\hat\omega) R` at
    :math:`\omega = 0`, from the Euclidean gradient (B, 3, 3) of :math:`R`."""
    G = grad_rotation @ rotation.transpose(-1, -2)
    return torch.stack(
        (G[:, 2, 1] - G[:, 1, 2], G[:, 0, 2] - G[:, 2, 0], G[:, 1, 0] - G[:, 0, 1]), dim=-1
    )


class ImplicitSolution(torch.autograd.Function):
    """Returns a solution of the solve unchanged; its backward is the implicit one.

    Inputs: ``free`` (a tuple of D bools, the solved coordinates), the data ``points2d``,
    ``visibility``, ``template``, ``basis``, ``gamma``, the held-fixed ``translation`` and
    ``log_scale`` (ignored where solved), and the (detached) solution ``rotation``,
    ``translation``, ``log_scale``, ``coefficients``, and optionally the exact Hessian of the
    free coordinates at the solution (B, D_free, D_free; recomputed when None). Outputs:
    rotation (B, 3, 3), translation
    (B, 2), log_scale (B,), coefficients (B, K); a held-fixed translation or scale is the
    corresponding input, passed through.
    """

    @staticmethod
    def forward(
        free,
        points2d,
        visibility,
        template,
        basis,
        gamma,
        translation_in,
        log_scale_in,
        rotation,
        translation,
        log_scale,
        coefficients,
        hessian=None,
    ):
        """Pass the solution through (held-fixed translation or scale from their inputs)."""
        translation_out = translation if free[3] else translation_in
        log_scale_out = log_scale if free[5] else log_scale_in
        return (
            rotation.clone(),
            translation_out.clone(),
            log_scale_out.clone(),
            coefficients.clone(),
        )

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save the data and the solution for the backward."""
        free = inputs[0]
        ctx.free = free
        ctx.has_hessian = len(inputs) > 12 and inputs[12] is not None
        hessian = (inputs[12],) if ctx.has_hessian else ()
        ctx.save_for_backward(*inputs[1:8], *output, *hessian)

    @staticmethod
    def backward(ctx, grad_rotation, grad_translation, grad_log_scale, grad_coefficients):
        """Solve ``H lambda = dL/dtheta`` at the solution and return ``-lambda^T dg/dphi``.

        First order only: a double backward would need the derivative of lambda, so
        ``create_graph=True`` is refused rather than silently treating it as constant.
        """
        if torch.is_grad_enabled():
            raise RuntimeError(
                "ttp.solvers: the implicit backward is first order only; double backward "
                "(create_graph=True) through a solve is not differentiable"
            )
        (u, v, T, Bs, gamma, t_in, ls_in, R, t, ls, c, *saved_hessian) = ctx.saved_tensors
        free = ctx.free
        needs = ctx.needs_input_grad[1:8]

        state = State(R, t if free[3] else t_in, ls if free[5] else ls_in, c)
        data = Correspondences(u, v, T, Bs, gamma)
        with torch.no_grad():
            if saved_hessian:
                H = saved_hessian[0]
            else:
                H = restrict(linearise(state, data).exact_hessian, free)
            local = torch.cat(
                (
                    rotation_gradient_to_local(grad_rotation, R),
                    grad_translation,
                    grad_log_scale[:, None],
                    grad_coefficients,
                ),
                dim=-1,
            )
            lam = _pseudo_solve(H, restrict(local, free))
            found = gradient_vjp(state, data, expand_free(lam, free))  # 0 where held fixed
        grads = [x if n else None for x, n in zip(found, needs, strict=True)]
        # a held-fixed translation or scale is an input of the objective and passes through to
        # the output; a solved one is not
        for i, (solved, grad_out) in enumerate(
            ((free[3], grad_translation), (free[5], grad_log_scale))
        ):
            if needs[5 + i]:
                grads[5 + i] = torch.zeros_like(grad_out) if solved else grads[5 + i] + grad_out
        return (None, *grads, None, None, None, None, None)
