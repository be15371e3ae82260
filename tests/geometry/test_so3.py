"""Tests for ``ttp.geometry.so3``: hat/vee, exp/log, the Jacobians, distances, random rotations.

References: scipy's ``Rotation`` (exp, log, angles), the Jacobians' closed forms evaluated in
50-digit ``mpmath`` arithmetic, and finite differences on the manifold computed with scipy.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

import mpmath
import numpy as np
import pytest
import torch
from builders import HARD_ANGLES, axis_angles_at, random_axis_angles, random_rotations, rotations_at
from geometry_checks import (
    asin_angle,
    assert_close,
    from_axis_angles,
    from_rotations,
    tangent_part,
    threshold_angles,
    to_numpy,
    unit,
    weighted_gradient,
)
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import stats
from scipy.spatial.transform import Rotation
from torch.autograd import forward_ad as fwAD
from torch.autograd import gradcheck, gradgradcheck

from ttp.geometry import (
    ShapeError,
    geodesic_distance,
    random_rotation,
    so3_exp,
    so3_hat,
    so3_left_jacobian,
    so3_left_jacobian_inverse,
    so3_log,
    so3_right_jacobian,
    so3_right_jacobian_inverse,
    so3_vee,
)
from ttp.geometry._series import (
    ASIN_OVER,
    ATAN_OVER,
    INVERSE_JACOBIAN_COEFFICIENT,
    ONE_MINUS_COS_OVER_THETA2,
    SIN_OVER_THETA,
    THETA_MINUS_SIN_OVER_THETA3,
    SeriesFunction,
)

F64 = torch.float64
#: torch emits this once, from its own code, when forward-mode AD first loads its decompositions
TORCH_JIT_WARNING = "ignore:`torch.jit.script` is deprecated:DeprecationWarning"
#: the singular angles every function must survive (values and gradients finite)
SINGULAR_ANGLES = (0.0, 1e-8, math.pi - 1e-6, math.pi)
#: unit axes for the near-pi tests: coordinate axes (both signs), axes whose largest component is
#: negative, ties between components
PI_AXES = (
    (1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, 0.0, 1.0),
    (-1.0, 0.0, 0.0),
    (0.0, 0.0, -1.0),
    (-0.8, 0.36, 0.48),
    (0.2, -0.9, 0.3),
    (0.1, 0.2, -0.97),
    (-1.0, -1.0, -1.0),
    (1.0, 1.0, 0.0),
    (0.3, -0.8, 0.52),
)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def scipy_exp(w: torch.Tensor) -> np.ndarray:
    wn = to_numpy(w)
    return Rotation.from_rotvec(wn.reshape(-1, 3)).as_matrix().reshape(*wn.shape[:-1], 3, 3)


def scipy_log(R: torch.Tensor) -> np.ndarray:
    Rn = to_numpy(R)
    return Rotation.from_matrix(Rn.reshape(-1, 3, 3)).as_rotvec().reshape(*Rn.shape[:-2], 3)


def flip_sign_at_pi(actual: np.ndarray, reference: np.ndarray, ambiguous: np.ndarray):
    """The reference with its sign chosen to match ``actual`` on the rows rotated by exactly pi."""
    ref = reference.copy()
    flip = ambiguous & (np.abs(actual + ref).max(-1) < np.abs(actual - ref).max(-1))
    ref[flip] *= -1
    return ref


def jvp(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, tangent: torch.Tensor):
    """``(fn(x), d/dt fn(x + t tangent))`` in forward-mode AD."""
    with fwAD.dual_level():
        primal, out_tangent = fwAD.unpack_dual(fn(fwAD.make_dual(x, tangent)))
    return primal, out_tangent


def reference_jacobian(w: np.ndarray, kind: str) -> np.ndarray:
    """``J_l``, ``J_r``, ``J_l^{-1}`` or ``J_r^{-1}`` from the closed form, in 50 digits."""
    sign = 1 if kind.startswith("left") else -1
    out = []
    with mpmath.workdps(50):
        for row in w.reshape(-1, 3):
            x, y, z = (mpmath.mpf(float(v)) for v in row)
            theta = mpmath.sqrt(x * x + y * y + z * z)
            if theta == 0:
                b, c, d = mpmath.mpf(1) / 2, mpmath.mpf(1) / 6, mpmath.mpf(1) / 12
            else:
                b = (1 - mpmath.cos(theta)) / theta**2
                c = (theta - mpmath.sin(theta)) / theta**3
                d = 1 / theta**2 - (1 + mpmath.cos(theta)) / (2 * theta * mpmath.sin(theta))
            K = mpmath.matrix([[0, -z, y], [z, 0, -x], [-y, x, 0]])
            if kind.endswith("inverse"):
                J = mpmath.eye(3) - sign * K / 2 + d * K * K
            else:
                J = mpmath.eye(3) + sign * b * K + c * K * K
            out.append(np.array(J.tolist(), dtype=float))
    return np.stack(out).reshape(*w.shape[:-1], 3, 3)


def fd_jacobian(w: np.ndarray, side: str, eps: float = 1e-6) -> np.ndarray:
    """Central differences on the manifold, with scipy's exp and log (float64, one vector).

    left: ``J_l(w) e_i ~ log(exp(w + eps e_i) exp(w)^T) / eps``;
    right: ``J_r(w) e_i ~ log(exp(w)^T exp(w + eps e_i)) / eps``.
    """
    R = Rotation.from_rotvec(w)
    cols = []
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps

        def f(s, e=e):
            moved = Rotation.from_rotvec(w + s * e)
            rel = moved * R.inv() if side == "left" else R.inv() * moved
            return rel.as_rotvec()

        cols.append((f(1.0) - f(-1.0)) / (2 * eps))
    return np.stack(cols, axis=-1)


# ----------------------------------------------------------------------------------------------
# the per-function table (shapes, batching, errors, singular inputs)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    fn: Callable[[torch.Tensor], torch.Tensor]
    arg: str
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    spec: str
    build: Callable  # (angles, dtype, generator) -> (n, *in_shape)
    series: tuple[SeriesFunction, ...] = ()
    to_angle: Callable[[float], float] = math.sqrt

    def hard_angles(self, dtype: torch.dtype) -> list[float]:
        return [*HARD_ANGLES, *threshold_angles(self.series, dtype, self.to_angle)]


_JAC = (ONE_MINUS_COS_OVER_THETA2, THETA_MINUS_SIN_OVER_THETA3)
_JAC_INV = (INVERSE_JACOBIAN_COEFFICIENT,)
CASES = {
    "so3_hat": Case(so3_hat, "omega", (3,), (3, 3), "(..., 3)", from_axis_angles),
    "so3_vee": Case(so3_vee, "matrix", (3, 3), (3,), "(..., 3, 3)", from_rotations),
    "so3_exp": Case(
        so3_exp,
        "axis_angle",
        (3,),
        (3, 3),
        "(..., 3)",
        from_axis_angles,
        (SIN_OVER_THETA, ONE_MINUS_COS_OVER_THETA2),
    ),
    "so3_log": Case(
        so3_log, "rotation", (3, 3), (3,), "(..., 3, 3)", from_rotations, (ASIN_OVER,), asin_angle
    ),
    "so3_left_jacobian": Case(
        so3_left_jacobian, "axis_angle", (3,), (3, 3), "(..., 3)", from_axis_angles, _JAC
    ),
    "so3_right_jacobian": Case(
        so3_right_jacobian, "axis_angle", (3,), (3, 3), "(..., 3)", from_axis_angles, _JAC
    ),
    "so3_left_jacobian_inverse": Case(
        so3_left_jacobian_inverse,
        "axis_angle",
        (3,),
        (3, 3),
        "(..., 3)",
        from_axis_angles,
        _JAC_INV,
    ),
    "so3_right_jacobian_inverse": Case(
        so3_right_jacobian_inverse,
        "axis_angle",
        (3,),
        (3, 3),
        "(..., 3)",
        from_axis_angles,
        _JAC_INV,
    ),
}
case_names = pytest.mark.parametrize("name", list(CASES))


def mixed_inputs(case: Case, dtype, generator, n_random: int = 8) -> torch.Tensor:
    """Hard angles (every branch) and random angles in (0, 6), in one batch."""
    angles = case.hard_angles(dtype) + (torch.rand(n_random, generator=generator) * 6).tolist()
    return case.build(angles, dtype, generator)


# ----------------------------------------------------------------------------------------------
# shapes, dtype, device, batching
# ----------------------------------------------------------------------------------------------


@case_names
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)], ids=["unbatched", "batched", "two_dims"])
def test_shape_dtype_device(name, batch, dtype, device, generator):
    case = CASES[name]
    x = case.build(torch.rand(max(math.prod(batch), 1), generator=generator) * 3, dtype, generator)
    x = x[0] if batch == () else x.reshape(*batch, *case.in_shape)
    out = case.fn(x.to(device))
    assert out.shape == (*batch, *case.out_shape)
    assert out.dtype == dtype
    assert out.device.type == device.type


@case_names
def test_batched_equals_looped(name, dtype, tol, device, generator):
    case = CASES[name]
    x = mixed_inputs(case, dtype, generator).to(device)
    batched = case.fn(x)
    looped = torch.stack([case.fn(xi) for xi in x])
    assert_close(batched, to_numpy(looped), tol)
    # two leading dims agree with one
    n = x.shape[0] // 2 * 2
    two = case.fn(x[:n].reshape(2, n // 2, *case.in_shape))
    assert_close(two.reshape(n, *case.out_shape), to_numpy(batched[:n]), tol)


def test_geodesic_distance_shapes_and_broadcasting(dtype, tol, device, generator):
    R1 = random_rotations(6, generator=generator, dtype=dtype).to(device)
    R2 = random_rotations(6, generator=generator, dtype=dtype).to(device)
    d = geodesic_distance(R1, R2)
    assert d.shape == (6,)
    assert d.dtype == dtype
    assert d.device.type == device.type
    assert geodesic_distance(R1[0], R2[0]).shape == ()
    two = geodesic_distance(R1.reshape(2, 3, 3, 3), R2.reshape(2, 3, 3, 3))
    assert two.shape == (2, 3)
    assert_close(two.reshape(6), to_numpy(d), tol)
    looped = torch.stack([geodesic_distance(a, b) for a, b in zip(R1, R2, strict=True)])
    assert_close(d, to_numpy(looped), tol)
    # broadcasting: one rotation against a batch, and (2, 1) against (3,)
    one = geodesic_distance(R1[0], R2)
    assert_close(one, to_numpy(geodesic_distance(R1[:1].expand(6, 3, 3), R2)), tol)
    grid = geodesic_distance(R1[:2, None], R2[:3])
    assert grid.shape == (2, 3)
    assert_close(grid[1, 2], to_numpy(geodesic_distance(R1[1], R2[2])), tol)


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


def _good_shape(case: Case) -> tuple[int, ...]:
    return (2, *case.in_shape)


def _bad_shapes(case: Case) -> list[tuple[int, ...]]:
    if case.in_shape == (3,):
        return [(2, 4), (), (3, 1)]
    return [(3, 4), (4, 3), (3,), (2, 9)]


@case_names
def test_error_non_tensor(name):
    case = CASES[name]
    with pytest.raises(TypeError, match=re.escape(f"{case.arg}: expected a torch.Tensor, got")):
        case.fn(np.zeros(_good_shape(case)))
    with pytest.raises(
        TypeError, match=re.escape(f"{case.arg}: expected a torch.Tensor, got list")
    ):
        case.fn(np.zeros(_good_shape(case)).tolist())


@case_names
@pytest.mark.parametrize("bad_dtype", [torch.int64, torch.int32, torch.bool])
def test_error_integer_dtype(name, bad_dtype):
    case = CASES[name]
    message = f"{case.arg}: expected a floating-point tensor, got dtype {bad_dtype}"
    with pytest.raises(TypeError, match=re.escape(message)):
        case.fn(torch.zeros(_good_shape(case), dtype=bad_dtype))


@case_names
def test_error_wrong_shape(name):
    case = CASES[name]
    for shape in _bad_shapes(case):
        got = "(" + ", ".join(map(str, shape)) + (",)" if len(shape) == 1 else ")")
        message = f"{case.arg}: expected shape {case.spec}, got {got}"
        with pytest.raises(ShapeError, match=re.escape(message)) as info:
            case.fn(torch.zeros(shape))
        assert isinstance(info.value, ValueError)


def test_geodesic_distance_errors():
    R = torch.eye(3)
    for which in ("rotation1", "rotation2"):

        def call(bad, which=which):
            return geodesic_distance(bad, R) if which == "rotation1" else geodesic_distance(R, bad)

        with pytest.raises(TypeError, match=re.escape(f"{which}: expected a torch.Tensor, got")):
            call(np.eye(3))
        with pytest.raises(TypeError, match=re.escape(f"{which}: expected a floating-point")):
            call(torch.eye(3, dtype=torch.int64))
        with pytest.raises(ShapeError, match=re.escape(f"{which}: expected shape (..., 3, 3)")):
            call(torch.zeros(3, 4))
        with pytest.raises(ValueError, match=re.escape("got (4, 3)")):
            call(torch.zeros(4, 3))
    message = "rotation2: expected dtype torch.float32 like rotation1, got torch.float64"
    with pytest.raises(TypeError, match=re.escape(message)):
        geodesic_distance(R, R.to(F64))


def test_geodesic_distance_error_non_broadcastable_batch():
    """Batch dimensions that do not broadcast are a shape error naming the argument."""
    R1 = torch.eye(3).expand(2, 3, 3)
    R2 = torch.eye(3).expand(4, 3, 3)
    with pytest.raises(ValueError, match="rotation2"):
        geodesic_distance(R1, R2)


def test_random_rotation_errors():
    for bad in (-1, (2, -1), (2, 1.5)):
        with pytest.raises(ValueError, match=re.escape("batch_shape: expected non-negative ints")):
            random_rotation(bad)
    with pytest.raises(TypeError, match=re.escape("batch_shape: expected an int or a tuple")):
        random_rotation("3")
    for bad in (torch.int64, torch.int32, torch.bool):
        with pytest.raises(TypeError, match=re.escape("dtype: expected a floating-point")):
            random_rotation(2, dtype=bad)


def test_random_rotation_error_float_batch_shape():
    """A float batch size is rejected with a message that names ``batch_shape``."""
    with pytest.raises((TypeError, ValueError), match="batch_shape"):
        random_rotation(2.0)


def test_random_rotation_error_dtype_not_a_dtype():
    """A dtype that is not a ``torch.dtype`` is a ``TypeError`` naming ``dtype``."""
    with pytest.raises(TypeError, match="dtype"):
        random_rotation(2, dtype="float32")


# ----------------------------------------------------------------------------------------------
# hat and vee
# ----------------------------------------------------------------------------------------------


def test_so3_hat_is_cross_product(dtype, tol, device, generator):
    # random vectors and vectors at the hard angles
    w = torch.cat(
        (torch.randn(10, 3, generator=generator), mixed_inputs(CASES["so3_hat"], F64, generator))
    )
    w = w.to(dtype)
    v = torch.randn(w.shape, generator=generator, dtype=F64).to(dtype)
    K = so3_hat(w.to(device))
    out = (K @ v.to(device)[..., None]).squeeze(-1)
    assert_close(out, np.cross(to_numpy(w), to_numpy(v)), tol)
    assert torch.equal(K, -K.transpose(-1, -2))
    expected = torch.tensor([[0.0, -3.0, 2.0], [3.0, 0.0, -1.0], [-2.0, 1.0, 0.0]])
    assert torch.equal(so3_hat(torch.tensor([1.0, 2.0, 3.0], dtype=dtype)), expected.to(dtype))


def test_so3_vee_values(dtype, tol, device, generator):
    w = torch.randn(10, 3, generator=generator, dtype=dtype).to(device)
    assert torch.equal(so3_vee(so3_hat(w)), w)
    M = torch.randn(10, 3, 3, generator=generator, dtype=dtype).to(device)
    m = to_numpy(M)
    expected = 0.5 * np.stack(
        (m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]), axis=-1
    )
    assert_close(so3_vee(M), expected, tol)
    # orthogonal projection onto so(3): the symmetric part is ignored
    assert_close(so3_vee(M + M.transpose(-1, -2)), np.zeros((10, 3)), tol)
    # at the hard angles, vee of scipy's rotation is sin(theta) times the unit axis
    w = axis_angles_at(HARD_ANGLES, generator=generator).to(dtype)
    theta = to_numpy(w.norm(dim=-1, keepdim=True))
    axis = np.divide(to_numpy(w), theta, out=np.zeros((len(theta), 3)), where=theta > 0)
    R = torch.from_numpy(scipy_exp(w)).to(dtype).to(device)
    assert_close(so3_vee(R), np.sin(theta) * axis, tol)


# ----------------------------------------------------------------------------------------------
# exp and log against scipy
# ----------------------------------------------------------------------------------------------


def test_so3_exp_matches_scipy_random(dtype, tol, device, generator):
    w = random_axis_angles(64, max_angle=3 * math.pi, generator=generator, dtype=dtype)
    assert_close(so3_exp(w.to(device)), scipy_exp(w), tol)


def test_so3_exp_matches_scipy_at_hard_angles(dtype, tol, device, generator):
    w = mixed_inputs(CASES["so3_exp"], dtype, generator, n_random=0)
    assert_close(so3_exp(w.to(device)), scipy_exp(w), tol)


def test_so3_log_matches_scipy_random(dtype, tol, device, generator):
    R = random_rotations(64, generator=generator, dtype=dtype)
    assert_close(so3_log(R.to(device)), scipy_log(R), tol)


def test_so3_log_matches_scipy_at_hard_angles(dtype, tol, device, generator):
    case = CASES["so3_log"]
    angles = np.array([*case.hard_angles(dtype), math.pi / 2 + 1e-4, math.pi / 2 - 1e-4])
    R = case.build(angles.tolist(), dtype, generator)
    out = to_numpy(so3_log(R.to(device)))
    ref = flip_sign_at_pi(out, scipy_log(R), angles == math.pi)
    assert_close(torch.from_numpy(out), ref, tol)
    assert np.all(np.linalg.norm(out, axis=-1) <= math.pi + 10 * torch.finfo(dtype).eps)


@pytest.mark.parametrize("axis", PI_AXES, ids=[str(a) for a in PI_AXES])
@pytest.mark.parametrize("offset", [1e-6, 0.0], ids=["pi-1e-6", "pi"])
def test_so3_log_near_pi_matches_scipy(axis, offset, dtype, tol, device):
    w = unit(axis) * (math.pi - offset)
    R = so3_exp(w).to(dtype)  # rotation built in float64, then rounded
    out = to_numpy(so3_log(R.to(device)))
    ref = scipy_log(R)
    if offset == 0.0:  # exactly pi: +-axis are the same rotation
        ref = flip_sign_at_pi(out[None], ref[None], np.array([True]))[0]
        assert np.linalg.norm(out) == pytest.approx(math.pi, abs=1e-6)
    else:  # 1e-6 away the sign is determined
        assert np.dot(out, ref) > 0
    assert_close(torch.from_numpy(out), ref, tol)


@pytest.mark.parametrize("axis", PI_AXES, ids=[str(a) for a in PI_AXES])
def test_so3_log_at_exact_pi_returns_axis_with_positive_largest_component(axis, dtype, tol, device):
    a = unit(axis)
    R = (2 * torch.outer(a, a) - torch.eye(3, dtype=F64)).to(dtype).to(device)  # symmetric
    out = so3_log(R).cpu().to(F64)
    assert out.norm().item() == pytest.approx(math.pi, abs=1e-6)
    assert out[out.abs().argmax()] > 0
    assert torch.allclose(out.abs(), (math.pi * a).abs(), atol=1e-5)
    assert_close(so3_exp(out), to_numpy(R), tol)


def test_so3_log_of_exp_is_identity_below_pi(dtype, tol, device, generator):
    w = random_axis_angles(64, max_angle=math.pi - 1e-3, generator=generator, dtype=dtype)
    assert_close(so3_log(so3_exp(w.to(device))), to_numpy(w), tol)


# ----------------------------------------------------------------------------------------------
# the Jacobians
# ----------------------------------------------------------------------------------------------

JACOBIANS = {
    "left": so3_left_jacobian,
    "right": so3_right_jacobian,
    "left_inverse": so3_left_jacobian_inverse,
    "right_inverse": so3_right_jacobian_inverse,
}


@pytest.mark.parametrize("kind", list(JACOBIANS))
def test_jacobian_matches_closed_form_at_hard_and_random_angles(
    kind, dtype, tol, device, generator
):
    name = "so3_" + kind.replace("left", "left_jacobian").replace("right", "right_jacobian")
    case = CASES[name]
    w = case.build([*case.hard_angles(dtype), 1.0, 2.0, 2.5, 3.0, 4.0], dtype, generator)
    assert_close(JACOBIANS[kind](w.to(device)), reference_jacobian(to_numpy(w), kind), tol)


@pytest.mark.parametrize("kind", list(JACOBIANS))
def test_jacobian_matches_finite_differences_on_the_manifold(kind, generator):
    angles = [0.0, 1e-8, 0.1, 0.5, 1.0, math.pi / 2, 2.5, math.pi - 1e-6, math.pi]
    angles += threshold_angles(_JAC + _JAC_INV, F64, math.sqrt)
    w = axis_angles_at(angles, generator=generator)
    side = kind.split("_")[0]
    fd = np.stack([fd_jacobian(wi, side) for wi in to_numpy(w)])
    if kind.endswith("inverse"):
        fd = np.linalg.inv(fd)
    torch.testing.assert_close(JACOBIANS[kind](w), torch.from_numpy(fd), atol=1e-8, rtol=1e-7)


def test_right_jacobian_is_transposed_and_negated_left(dtype, tol, device, generator):
    w = mixed_inputs(CASES["so3_left_jacobian"], dtype, generator).to(device)
    Jr = so3_right_jacobian(w)
    assert_close(Jr, to_numpy(so3_left_jacobian(w).transpose(-1, -2)), tol)
    assert_close(Jr, to_numpy(so3_left_jacobian(-w)), tol)
    Jr_inv = so3_right_jacobian_inverse(w)
    assert_close(Jr_inv, to_numpy(so3_left_jacobian_inverse(w).transpose(-1, -2)), tol)
    assert_close(Jr_inv, to_numpy(so3_left_jacobian_inverse(-w)), tol)


def test_jacobian_times_inverse_is_identity_including_near_pi(dtype, tol, device, generator):
    angles = [*HARD_ANGLES, math.pi - 1e-3, 2.0, 3.0, 4.0, 5.0]
    angles += threshold_angles(_JAC + _JAC_INV, dtype, math.sqrt)
    w = axis_angles_at(angles, generator=generator).to(dtype).to(device)
    eye = np.broadcast_to(np.eye(3), (len(angles), 3, 3))
    assert_close(so3_left_jacobian(w) @ so3_left_jacobian_inverse(w), eye, tol)
    assert_close(so3_left_jacobian_inverse(w) @ so3_left_jacobian(w), eye, tol)
    assert_close(so3_right_jacobian(w) @ so3_right_jacobian_inverse(w), eye, tol)


@pytest.mark.filterwarnings(TORCH_JIT_WARNING)
def test_exp_derivative_is_the_jacobian_relation(dtype, tol, device, generator):
    """d/dt exp(w + t d) = hat(J_l(w) d) exp(w) = exp(w) hat(J_r(w) d), in forward mode."""
    w = mixed_inputs(CASES["so3_left_jacobian"], dtype, generator).to(device)
    d = torch.randn(w.shape, generator=generator, dtype=dtype).to(device)
    R, dR = jvp(so3_exp, w, d)
    left = so3_hat((so3_left_jacobian(w) @ d[..., None]).squeeze(-1)) @ R
    right = R @ so3_hat((so3_right_jacobian(w) @ d[..., None]).squeeze(-1))
    assert_close(dR, to_numpy(left), tol)
    assert_close(dR, to_numpy(right), tol)
    # and backward mode agrees with forward mode: <vjp(M), d> = <M, jvp(d)>
    M = torch.randn(R.shape, generator=generator, dtype=dtype).to(device)
    w_leaf = w.detach().clone().requires_grad_()
    (g,) = torch.autograd.grad((so3_exp(w_leaf) * M).sum(), w_leaf)
    assert_close((g * d).sum(-1), to_numpy((dR * M).sum((-1, -2))), tol)


@pytest.mark.filterwarnings(TORCH_JIT_WARNING)
def test_log_derivative_inverts_exp_derivative(generator):
    """d/dt log(exp(w + t d)) = d for |w| < pi, including the near-pi branch."""
    angles = [0.0, 1e-8, 0.06, 0.0681, 0.07, 0.5, 1.0, math.pi / 2 + 1e-3, 2.5, 3.0]
    angles += [math.pi - 1e-3, math.pi - 1e-6]
    w = axis_angles_at(angles, generator=generator)
    d = torch.randn(w.shape, generator=generator, dtype=F64)
    _, dw = jvp(lambda v: so3_log(so3_exp(v)), w, d)
    torch.testing.assert_close(dw, d, atol=1e-10, rtol=1e-8)


# ----------------------------------------------------------------------------------------------
# gradients: gradcheck, gradgradcheck, finite at singular inputs
# ----------------------------------------------------------------------------------------------

#: float64 angles away from every branch switch (thresholds, pi/2, pi), except 0 and 1e-8
GRADCHECK_ANGLES = [0.0, 1e-8, 0.1, 0.5, 1.0, 2.0, 3.0, math.pi - 1e-3, 4.0, 7.0]


def _gradcheck_inputs(name: str, generator) -> torch.Tensor:
    case = CASES[name]
    if case.in_shape == (3,):
        angles = GRADCHECK_ANGLES + threshold_angles(case.series, F64, math.sqrt)
        return case.build(angles, F64, generator)
    # so3_log / so3_vee: c = 0 (pi/2) and the asin threshold are switches; stay off them
    angles = [0.0, 1e-8, 0.03, 0.065, 0.072, 0.5, 1.2, 1.7, 2.5, 3.0, math.pi - 1e-3]
    return case.build(angles, F64, generator)


@case_names
def test_gradcheck(name, generator):
    x = _gradcheck_inputs(name, generator).requires_grad_()
    assert gradcheck(CASES[name].fn, (x,))


@pytest.mark.parametrize("name", ["so3_exp", "so3_log"])
def test_gradgradcheck(name, generator):
    x = _gradcheck_inputs(name, generator)[::2].detach().requires_grad_()
    assert gradgradcheck(CASES[name].fn, (x,))


def test_gradcheck_geodesic_distance(generator):
    R1 = random_rotations(5, generator=generator, dtype=F64)
    R2 = R1 @ rotations_at([0.3, 1.0, 2.0, 2.8, 1.5], generator=generator)
    assert gradcheck(geodesic_distance, (R1.requires_grad_(), R2.requires_grad_()))


def _singular_inputs(case: Case, dtype, generator) -> torch.Tensor:
    angles = list(SINGULAR_ANGLES) + threshold_angles(case.series, dtype, case.to_angle)
    parts = [case.build(angles, dtype, generator)]
    for axis in ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (-0.8, 0.36, 0.48)):
        w = unit(axis)[None] * torch.tensor(angles, dtype=F64)[:, None]
        parts.append(w.to(dtype) if case.in_shape == (3,) else so3_exp(w).to(dtype))
    if case.in_shape == (3, 3):  # exactly symmetric rotations by pi: vee is exactly zero
        a = unit((-0.8, 0.36, 0.48))
        parts.append((2 * torch.outer(a, a) - torch.eye(3, dtype=F64)).to(dtype)[None])
        parts.append(torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=dtype))[None])
    return torch.cat(parts)


@case_names
def test_finite_values_and_gradients_at_singular_angles(name, dtype, device, generator):
    case = CASES[name]
    x = _singular_inputs(case, dtype, generator).to(device).requires_grad_()
    out = case.fn(x)
    assert torch.isfinite(out).all()
    (grad,) = torch.autograd.grad(out.sum(), x)
    assert torch.isfinite(grad).all()
    # per element too (a batch could hide a NaN that a lone input produces)
    for xi in x.detach():
        xi = xi.clone().requires_grad_()
        (gi,) = torch.autograd.grad(case.fn(xi).sum(), xi)
        assert torch.isfinite(gi).all(), xi


def relative_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-row ``|a - b| / |b|`` over everything but the first dimension."""
    return (a - b).flatten(1).norm(dim=-1) / b.flatten(1).norm(dim=-1)


#: angles around both dtypes' switch points and elsewhere, for float32-vs-float64 gradients
DTYPE_ANGLES = [1e-4, 0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.3, 1.6, 2.0, 2.5, 3.0]


@pytest.mark.parametrize(
    "name",
    [
        "so3_exp",
        "so3_left_jacobian",
        "so3_right_jacobian",
        "so3_left_jacobian_inverse",
        "so3_right_jacobian_inverse",
    ],
)
def test_float32_gradients_match_float64(name, generator):
    """The per-dtype thresholds keep float32 gradients at float32 accuracy (~eps^(5/6))."""
    case = CASES[name]
    angles = DTYPE_ANGLES + threshold_angles(case.series, torch.float32, math.sqrt)
    w = case.build(angles, torch.float32, generator)
    g32 = weighted_gradient(case.fn, w)
    g64 = weighted_gradient(case.fn, w.to(F64))
    assert relative_error(g32, g64).max() < 2e-5


def test_so3_log_riemannian_gradient_is_dtype_independent(generator):
    """The tangent part of the float32 gradient of so3_log matches float64's at the same input."""
    angles = DTYPE_ANGLES + threshold_angles((ASIN_OVER,), torch.float32, asin_angle)
    R = rotations_at(angles, generator=generator, dtype=torch.float32)
    R64 = R.to(F64)
    t32 = tangent_part(weighted_gradient(so3_log, R), R64)
    t64 = tangent_part(weighted_gradient(so3_log, R64), R64)
    assert relative_error(t32, t64).max() < 2e-5


@pytest.mark.parametrize("where", ["series_switch", "pi_over_2"])
def test_so3_log_riemannian_gradient_is_continuous_across_branches(where):
    """Just below and just above a branch switch, the tangent part of the gradient agrees."""
    axis = unit((0.3, -0.8, 0.52))
    t = asin_angle(ASIN_OVER.threshold(F64)) if where == "series_switch" else math.pi / 2
    R = so3_exp(axis[None] * torch.tensor([t * (1 - 1e-7), t * (1 + 1e-7)], dtype=F64)[:, None])
    # the two inputs really are on different branches
    s2 = (so3_vee(R) ** 2).sum(-1)
    c = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    if where == "series_switch":
        assert s2[0] < ASIN_OVER.threshold(F64) <= s2[1]
    else:
        assert c[0] >= 0 > c[1]
    T = tangent_part(weighted_gradient(so3_log, R), R)
    assert relative_error(T[:1], T[1:]).item() < 1e-5


@pytest.mark.parametrize("where", ["float64_series_switch", "float32_vs_float64"])
def test_so3_log_euclidean_gradient_does_not_depend_on_the_series_branch(where):
    """The asin series is an accuracy device, so the whole Euclidean gradient (which the module
    promises, "so gradcheck applies") must not change across it: neither just below vs just
    above the float64 switch, nor between float32 (series branch at 0.3) and float64 (closed
    form at 0.3) for the same matrix."""
    axis = unit((0.3, -0.8, 0.52))
    if where == "float64_series_switch":
        t = asin_angle(ASIN_OVER.threshold(F64))
        R = so3_exp(axis[None] * torch.tensor([t * (1 - 1e-7), t * (1 + 1e-7)], dtype=F64)[:, None])
        G = weighted_gradient(so3_log, R)
        assert relative_error(G[:1], G[1:]).item() < 1e-5
    else:
        R = so3_exp(axis[None] * 0.3).to(torch.float32)
        g32 = weighted_gradient(so3_log, R)
        g64 = weighted_gradient(so3_log, R.to(F64))
        assert relative_error(g32, g64).item() < 2e-5


def test_geodesic_distance_float32_gradients_match_float64(generator):
    # away from 0, where the direction of vee(R1^T R2) is ill-conditioned in float32
    angles = [a for a in DTYPE_ANGLES if a >= 0.1]
    R1 = random_rotations(len(angles), generator=generator, dtype=F64)
    R2 = (R1 @ rotations_at(angles, generator=generator)).to(torch.float32)
    R1 = R1.to(torch.float32)
    g32 = weighted_gradient(lambda a: geodesic_distance(a, R2), R1)
    g64 = weighted_gradient(lambda a: geodesic_distance(a, R2.to(F64)), R1.to(F64))
    assert relative_error(g32, g64).max() < 2e-5


def _mp_rotation(w: torch.Tensor) -> list[list[mpmath.mpf]]:
    """``exp(hat(w))`` in 40 digits (Rodrigues)."""
    with mpmath.workdps(40):
        x, y, z = (mpmath.mpf(float(v)) for v in w)
        theta = mpmath.sqrt(x * x + y * y + z * z)
        K = mpmath.matrix([[0, -z, y], [z, 0, -x], [-y, x, 0]]) / theta
        R = mpmath.eye(3) + mpmath.sin(theta) * K + (1 - mpmath.cos(theta)) * K * K
        return [[R[i, j] for j in range(3)] for i in range(3)]


@pytest.mark.parametrize("dtype", [F64, torch.float32], ids=["f64", "f32"])
def test_so3_log_as_accurate_below_its_series_switch_as_above(dtype, generator):
    """Around the atan series' switch, so3_log of the correctly rounded rotation is within
    2 eps of the angle (relative) and the Jacobian of log(exp(w)) within 4 eps of the
    identity, on both sides. With five series terms the float64 errors just below the switch
    were 253 eps and 2726 eps (kornia, roma and PyTorch3D stay within about 2 eps)."""
    eps = torch.finfo(dtype).eps
    switch = math.atan(math.sqrt(ATAN_OVER.threshold(dtype)))
    for relative in (0.9, 0.99, 0.999, 1.001, 1.01, 1.1):
        axis = torch.randn(3, generator=generator, dtype=F64)
        w = axis / axis.norm() * switch * relative
        R = torch.tensor([[float(v) for v in row] for row in _mp_rotation(w)], dtype=dtype)
        value_error = (so3_log(R).double() - w).abs().max() / (eps * switch)
        assert value_error < 2.0, (relative, value_error)
        J = torch.autograd.functional.jacobian(lambda x: so3_log(so3_exp(x)), w.to(dtype))
        jacobian_error = (J.double() - torch.eye(3, dtype=F64)).abs().max() / eps
        assert jacobian_error < 4.0, (relative, jacobian_error)


def test_long_series_equals_horner():
    """The cumulative-product evaluation of a long series is the polynomial."""
    f = SeriesFunction(lambda x: x, [1.0 / (k + 1) for k in range(12)])
    x = torch.linspace(0, 0.5, 11, dtype=F64)
    expected = sum(x**k / (k + 1) for k in range(11))
    torch.testing.assert_close(f.series(x), expected, rtol=1e-15, atol=0)


def test_so3_log_gradient_at_identity_is_vee(dtype, device):
    eye = torch.eye(3, dtype=dtype, device=device)
    jac_log = torch.autograd.functional.jacobian(so3_log, eye)
    # d vee / d R, written out: w_0 = (R21 - R12)/2, w_1 = (R02 - R20)/2, w_2 = (R10 - R01)/2
    expected = torch.zeros(3, 3, 3, dtype=F64)
    for i, (p, m) in enumerate([((2, 1), (1, 2)), ((0, 2), (2, 0)), ((1, 0), (0, 1))]):
        expected[(i, *p)] = 0.5
        expected[(i, *m)] = -0.5
    assert_close(jac_log, expected.numpy(), {"atol": 0.0, "rtol": 0.0})
    assert torch.equal(jac_log, torch.autograd.functional.jacobian(so3_vee, eye))
    # and numerically: central differences of so3_log at the identity, entry by entry
    eps = 1e-6
    fd = torch.zeros(3, 3, 3, dtype=F64)
    eye64 = torch.eye(3, dtype=F64)
    for r in range(3):
        for c in range(3):
            e = torch.zeros(3, 3, dtype=F64)
            e[r, c] = eps
            fd[:, r, c] = (so3_log(eye64 + e) - so3_log(eye64 - e)) / (2 * eps)
    torch.testing.assert_close(fd, expected, atol=1e-9, rtol=0)


def test_geodesic_distance_finite_gradients_at_zero_and_pi(dtype, device, generator):
    R = random_rotations(4, generator=generator, dtype=dtype).to(device)
    R1 = R.clone().requires_grad_()
    R2 = R.clone().requires_grad_()
    d = geodesic_distance(R1, R2)
    assert torch.equal(d, torch.zeros_like(d))
    g1, g2 = torch.autograd.grad(d.sum(), (R1, R2))
    # documented: the zero subgradient at distance 0
    assert torch.equal(g1, torch.zeros_like(g1))
    assert torch.equal(g2, torch.zeros_like(g2))
    flips = rotations_at([math.pi] * 4, generator=generator, dtype=dtype).to(device)
    R2 = (R @ flips).requires_grad_()
    R1 = R.clone().requires_grad_()
    d = geodesic_distance(R1, R2)
    torch.testing.assert_close(
        d.cpu().to(F64), torch.full((4,), math.pi, dtype=F64), atol=1e-5, rtol=0
    )
    g1, g2 = torch.autograd.grad(d.sum(), (R1, R2))
    assert torch.isfinite(g1).all()
    assert torch.isfinite(g2).all()
    sym = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype, device=device))
    eye = torch.eye(3, dtype=dtype, device=device).requires_grad_()
    d = geodesic_distance(eye, sym.requires_grad_())
    assert d.item() == pytest.approx(math.pi)
    assert all(torch.isfinite(g).all() for g in torch.autograd.grad(d, (eye, sym)))


# ----------------------------------------------------------------------------------------------
# geodesic distance values
# ----------------------------------------------------------------------------------------------


def test_geodesic_distance_matches_scipy_random(dtype, tol, device, generator):
    R1 = random_rotations(64, generator=generator, dtype=dtype)
    R2 = random_rotations(64, generator=generator, dtype=dtype)
    ref = (
        Rotation.from_matrix(to_numpy(R1)).inv() * Rotation.from_matrix(to_numpy(R2))
    ).magnitude()
    assert_close(geodesic_distance(R1.to(device), R2.to(device)), ref, tol)


def test_geodesic_distance_matches_scipy_at_hard_angles(dtype, tol, device, generator):
    angles = [*HARD_ANGLES, math.pi / 2 + 1e-4, 3.0]
    R1 = random_rotations(len(angles), generator=generator, dtype=F64)
    R2 = R1 @ rotations_at(angles, generator=generator)
    R1, R2 = R1.to(dtype), R2.to(dtype)
    ref = (
        Rotation.from_matrix(to_numpy(R1)).inv() * Rotation.from_matrix(to_numpy(R2))
    ).magnitude()
    assert_close(geodesic_distance(R1.to(device), R2.to(device)), ref, tol)
    # and the angle that was put in, to the precision of the dtype
    assert_close(geodesic_distance(R1, R2), np.array(angles), tol)


def test_geodesic_distance_keeps_precision_at_1e_8(dtype, device, generator):
    angle = 1e-8
    R = rotations_at([angle] * 3, generator=generator, dtype=dtype).to(device)
    eye = torch.eye(3, dtype=dtype, device=device)
    d = geodesic_distance(R, eye)
    torch.testing.assert_close(
        d.cpu().to(F64), torch.full((3,), angle, dtype=F64), atol=0, rtol=1e-5
    )
    torch.testing.assert_close(geodesic_distance(eye, R), d)
    # the test is discriminating: acos of the trace loses this angle entirely
    c = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    assert torch.all(torch.acos(c.clamp(-1, 1)) == 0)


def test_geodesic_distance_is_invariant_and_symmetric(dtype, tol, device, generator):
    R1, R2, Q = (random_rotations(8, generator=generator, dtype=dtype).to(device) for _ in "abc")
    d = geodesic_distance(R1, R2)
    assert_close(geodesic_distance(R2, R1), to_numpy(d), tol)
    assert_close(geodesic_distance(Q @ R1, Q @ R2), to_numpy(d), tol)
    assert_close(geodesic_distance(R1 @ Q, R2 @ Q), to_numpy(d), tol)
    log_norm = so3_log(R1.transpose(-1, -2) @ R2).norm(dim=-1)
    assert_close(d, to_numpy(log_norm), tol)


# ----------------------------------------------------------------------------------------------
# random_rotation
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("batch_shape", "shape"),
    [((), ()), (5, (5,)), ((2, 3), (2, 3)), (0, (0,)), (torch.Size([4]), (4,)), ([2, 1], (2, 1))],
)
def test_random_rotation_shapes(batch_shape, shape, dtype, device):
    g = torch.Generator(device=device).manual_seed(3)
    R = random_rotation(batch_shape, generator=g, dtype=dtype, device=device)
    assert R.shape == (*shape, 3, 3)
    assert R.dtype == dtype
    assert R.device.type == device.type


def test_random_rotation_default_dtype_and_generator_device():
    R = random_rotation(3)
    assert R.dtype == torch.get_default_dtype()
    assert R.device.type == "cpu"
    previous = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    try:
        assert random_rotation(3).dtype == F64
    finally:
        torch.set_default_dtype(previous)
    g = torch.Generator().manual_seed(0)
    assert random_rotation(2, generator=g).device == g.device


def test_random_rotation_is_reproducible_with_seeded_generator(dtype, device):
    def draw(seed):
        g = torch.Generator(device=device).manual_seed(seed)
        return random_rotation((4, 2), generator=g, dtype=dtype, device=device)

    assert torch.equal(draw(7), draw(7))
    assert not torch.allclose(draw(7), draw(8))
    g = torch.Generator(device=device).manual_seed(7)
    first = random_rotation(3, generator=g, dtype=dtype, device=device)
    second = random_rotation(3, generator=g, dtype=dtype, device=device)
    assert not torch.allclose(first, second)


def test_random_rotation_is_orthonormal_with_det_one(dtype, tol, device, generator):
    R = random_rotation(256, generator=generator, dtype=dtype).to(device)
    eye = np.broadcast_to(np.eye(3), (256, 3, 3))
    assert_close(R @ R.transpose(-1, -2), eye, tol)
    assert_close(torch.linalg.det(R), np.ones(256), tol)


@pytest.fixture(scope="module")
def haar_samples() -> torch.Tensor:
    return random_rotation(20000, generator=torch.Generator().manual_seed(1234), dtype=F64)


def _haar_angle_cdf(theta):
    return (theta - np.sin(theta)) / np.pi


def test_random_rotation_moments_match_haar(haar_samples):
    R = haar_samples
    # each entry of a Haar rotation is uniform on [-1, 1]: mean 0 (sd 0.0041 over 20000
    # samples), mean square 1/3 (sd 0.0021)
    assert R.mean(0).abs().max() < 0.02
    assert ((R**2).mean(0) - 1 / 3).abs().max() < 0.012
    # the trace 1 + 2 cos(theta) has mean 0 under Haar measure
    assert R.diagonal(dim1=-2, dim2=-1).sum(-1).mean().abs() < 0.03


def test_random_rotation_angle_follows_haar_density(haar_samples):
    angles = geodesic_distance(haar_samples, torch.eye(3, dtype=F64)).numpy()
    assert angles.min() >= 0 and angles.max() <= math.pi
    assert stats.kstest(angles, _haar_angle_cdf).pvalue > 1e-3
    # entries are uniform on [-1, 1]
    for i, j in [(0, 0), (1, 2), (2, 1)]:
        assert stats.kstest(haar_samples[:, i, j].numpy(), stats.uniform(-1, 2).cdf).pvalue > 1e-3
    # the KS test has power: uniformly distributed angles (not Haar) are rejected
    uniform = random_axis_angles(20000, generator=torch.Generator().manual_seed(5), dtype=F64)
    assert stats.kstest(uniform.norm(dim=-1).numpy(), _haar_angle_cdf).pvalue < 1e-6


# ----------------------------------------------------------------------------------------------
# properties (hypothesis, the "ci" profile from conftest)
# ----------------------------------------------------------------------------------------------

vectors = hnp.arrays(np.float64, (3,), elements=st.floats(-10.0, 10.0))
below_pi = hnp.arrays(np.float64, (3,), elements=st.floats(-1.8, 1.8))  # norm < 3.12 < pi
quaternions = hnp.arrays(np.float64, (4,), elements=st.floats(-1.0, 1.0))


@given(vectors)
def test_property_exp_is_a_rotation(w):
    R = so3_exp(torch.from_numpy(w))
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64), atol=1e-12, rtol=0)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)


@given(below_pi)
def test_property_log_of_exp(w):
    out = so3_log(so3_exp(torch.from_numpy(w)))
    torch.testing.assert_close(out, torch.from_numpy(w), atol=1e-10, rtol=1e-10)


@given(quaternions)
def test_property_exp_of_log(q):
    assume(np.linalg.norm(q) > 0.1)
    R = torch.from_numpy(Rotation.from_quat(q, scalar_first=True).as_matrix())
    w = so3_log(R)
    assert w.norm().item() <= math.pi + 1e-12
    torch.testing.assert_close(so3_exp(w), R, atol=1e-12, rtol=0)


@given(vectors, vectors)
def test_property_hat_vee(a, b):
    a_t, b_t = torch.from_numpy(a), torch.from_numpy(b)
    assert torch.equal(so3_vee(so3_hat(a_t)), a_t)
    torch.testing.assert_close(
        so3_hat(a_t) @ b_t, torch.from_numpy(np.cross(a, b)), atol=1e-12, rtol=0
    )


@given(hnp.arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0)))
def test_property_jacobian_inverse(w):
    w_t = torch.from_numpy(w)
    eye = torch.eye(3, dtype=F64)
    exact = {"atol": 1e-12, "rtol": 0.0}
    left = so3_left_jacobian(w_t) @ so3_left_jacobian_inverse(w_t)
    torch.testing.assert_close(left, eye, **exact)
    right = so3_right_jacobian(w_t) @ so3_right_jacobian_inverse(w_t)
    torch.testing.assert_close(right, eye, **exact)
    torch.testing.assert_close(so3_right_jacobian(w_t), so3_left_jacobian(w_t).T, **exact)


@given(quaternions, quaternions, quaternions)
def test_property_geodesic_distance_is_a_metric(q1, q2, q3):
    for q in (q1, q2, q3):
        assume(np.linalg.norm(q) > 0.1)
    R1, R2, R3 = (
        torch.from_numpy(Rotation.from_quat(q, scalar_first=True).as_matrix()) for q in (q1, q2, q3)
    )
    d12, d23, d13 = geodesic_distance(R1, R2), geodesic_distance(R2, R3), geodesic_distance(R1, R3)
    assert 0 <= d12 <= math.pi
    assert d13 <= d12 + d23 + 1e-12
    ref = (Rotation.from_matrix(R1.numpy()).inv() * Rotation.from_matrix(R2.numpy())).magnitude()
    assert d12.item() == pytest.approx(ref, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# rotation validity at the entry of the functions that need a rotation


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_functions_needing_a_rotation_refuse_reflections_and_non_rotations(dtype):
    from ttp.geometry import geodesic_distance, matrix_to_axis_angle, matrix_to_quaternion

    rotation = so3_exp(torch.tensor([[0.3, -0.2, 2.9]], dtype=dtype))
    reflection = rotation * torch.tensor([1.0, 1.0, -1.0], dtype=dtype)
    stretched = 1.01 * rotation
    nan = torch.full((1, 3, 3), float("nan"), dtype=dtype)
    functions = {
        "so3_log": lambda r: so3_log(r),
        "matrix_to_axis_angle": lambda r: matrix_to_axis_angle(r),
        "matrix_to_quaternion": lambda r: matrix_to_quaternion(r),
        "geodesic_distance": lambda r: geodesic_distance(r, rotation),
    }
    for function in functions.values():
        for bad, message in (
            (reflection, "reflection"),
            (stretched, "orthonormal"),
            (nan, "finite"),
        ):
            with pytest.raises(ValueError, match=message):
                function(bad)
        function(rotation)  # a rotation passes
    # so3_log of a reflection without the check is the silent wrong answer the check prevents
    assert not torch.allclose(so3_exp(so3_log(reflection, check=False)), reflection, atol=1e-3)


def test_rotation_check_tolerates_rounding_of_float32_rotations_in_float64():
    g = torch.Generator().manual_seed(0)
    rotation = so3_exp(torch.randn(1000, 3, generator=g))  # float32
    composed = rotation
    for _ in range(20):  # rounding accumulated over a chain of products
        composed = composed @ rotation
    so3_log(composed)
    so3_log(composed.double())
    assert torch.isfinite(so3_log(composed.double())).all()
