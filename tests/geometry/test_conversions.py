"""Tests for ``ttp.geometry.conversions``: quaternions, axis-angle, matrices and the 6D form.

Quaternions are (w, x, y, z); scipy's ``Rotation`` is the reference (``scalar_first=True``).
``q`` and ``-q`` are one rotation: ttp standardises to ``w >= 0``, so comparisons are exact
except at a rotation by exactly pi (``w = 0``), where they are up to sign.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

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
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck

from ttp.geometry import (
    ShapeError,
    axis_angle_to_matrix,
    axis_angle_to_quaternion,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_axis_angle,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
    so3_exp,
    so3_log,
    standardize_quaternion,
)
from ttp.geometry._series import (
    ASIN_OVER,
    COS_HALF,
    ONE_MINUS_COS_OVER_THETA2,
    SIN_HALF_OVER_THETA,
    SIN_OVER_THETA,
    SeriesFunction,
)

F64 = torch.float64
#: the singular angles every function must survive (values and gradients finite)
SINGULAR_ANGLES = (0.0, 1e-8, math.pi - 1e-6, math.pi)
#: coordinate axes, axes whose largest component is negative, ties
PI_AXES = (
    (1.0, 0.0, 0.0),
    (0.0, -1.0, 0.0),
    (0.0, 0.0, 1.0),
    (-0.8, 0.36, 0.48),
    (0.1, 0.2, -0.97),
    (-1.0, -1.0, -1.0),
    (1.0, 1.0, 0.0),
)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def up_to_sign(actual: np.ndarray, reference: np.ndarray, ambiguous: np.ndarray) -> np.ndarray:
    """The reference with its sign chosen to match ``actual`` on the ``ambiguous`` rows."""
    ref = reference.copy()
    flip = ambiguous & (np.abs(actual + ref).max(-1) < np.abs(actual - ref).max(-1))
    ref[flip] *= -1
    return ref


def scipy_quat(R: torch.Tensor) -> np.ndarray:
    Rn = to_numpy(R)
    q = Rotation.from_matrix(Rn.reshape(-1, 3, 3)).as_quat(scalar_first=True, canonical=True)
    return q.reshape(*Rn.shape[:-2], 4)


def scipy_from_quat(q: torch.Tensor) -> Rotation:
    return Rotation.from_quat(to_numpy(q).reshape(-1, 4), scalar_first=True)


def quaternions_at(angles, dtype, generator, *, scaled: bool = True) -> torch.Tensor:
    """(n, 4) quaternions of rotations by ``angles`` (scipy), with random signs and norms."""
    w = to_numpy(axis_angles_at(angles, generator=generator))
    q = torch.from_numpy(Rotation.from_rotvec(w).as_quat(scalar_first=True))
    if scaled:
        n = q.shape[0]
        sign = torch.where(torch.rand(n, 1, generator=generator, dtype=F64) < 0.5, -1.0, 1.0)
        q = q * sign * (0.5 + 1.5 * torch.rand(n, 1, generator=generator, dtype=F64))
    return q.to(dtype)


def rotations_6d_with_matrices(angles, dtype, generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 6) unnormalised 6D forms of scipy rotations by ``angles`` (rows scaled by positive
    numbers, a2 sheared by a1, neither of which changes the rotation), and the (n, 3, 3)
    float64 rotations themselves."""
    w = to_numpy(axis_angles_at(angles, generator=generator))
    R = torch.from_numpy(Rotation.from_rotvec(w).as_matrix())
    a1, a2 = R[:, 0], R[:, 1]
    n = R.shape[0]
    s1 = 0.5 + 2 * torch.rand(n, 1, generator=generator, dtype=F64)
    s2 = 0.5 + 2 * torch.rand(n, 1, generator=generator, dtype=F64)
    k = torch.randn(n, 1, generator=generator, dtype=F64)
    return torch.cat((s1 * a1, s2 * a2 + k * a1), dim=-1).to(dtype), R


def rotations_6d_at(angles, dtype, generator) -> torch.Tensor:
    return rotations_6d_with_matrices(angles, dtype, generator)[0]


def reference_6d_to_matrix(x: np.ndarray) -> np.ndarray:
    """Gram-Schmidt by QR: Q's columns with R's diagonal made positive, stacked as rows."""
    out = []
    for row in x.reshape(-1, 6):
        Q, Rq = np.linalg.qr(np.stack((row[:3], row[3:]), axis=-1))
        Q = Q * np.sign(np.diag(Rq))
        b1, b2 = Q[:, 0], Q[:, 1]
        out.append(np.stack((b1, b2, np.cross(b1, b2))))
    return np.stack(out).reshape(*x.shape[:-1], 3, 3)


def _half_asin_angle(x: float) -> float:
    return 2 * math.asin(math.sqrt(x))


# ----------------------------------------------------------------------------------------------
# the per-function table
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    fn: Callable[[torch.Tensor], torch.Tensor]
    arg: str
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    build: Callable  # (angles, dtype, generator) -> (n, *in_shape)
    series: tuple[SeriesFunction, ...] = ()
    to_angle: Callable[[float], float] = math.sqrt

    @property
    def spec(self) -> str:
        return "(..., " + ", ".join(map(str, self.in_shape)) + ")"

    def hard_angles(self, dtype: torch.dtype) -> list[float]:
        return [*HARD_ANGLES, *threshold_angles(self.series, dtype, self.to_angle)]


_EXP = (SIN_OVER_THETA, ONE_MINUS_COS_OVER_THETA2)
CASES = {
    "standardize_quaternion": Case(
        standardize_quaternion, "quaternion", (4,), (4,), quaternions_at
    ),
    "quaternion_to_matrix": Case(quaternion_to_matrix, "quaternion", (4,), (3, 3), quaternions_at),
    "matrix_to_quaternion": Case(matrix_to_quaternion, "matrix", (3, 3), (4,), from_rotations),
    "axis_angle_to_quaternion": Case(
        axis_angle_to_quaternion,
        "axis_angle",
        (3,),
        (4,),
        from_axis_angles,
        (COS_HALF, SIN_HALF_OVER_THETA),
    ),
    "quaternion_to_axis_angle": Case(
        quaternion_to_axis_angle,
        "quaternion",
        (4,),
        (3,),
        quaternions_at,
        (ASIN_OVER,),
        _half_asin_angle,
    ),
    "axis_angle_to_matrix": Case(
        axis_angle_to_matrix, "axis_angle", (3,), (3, 3), from_axis_angles, _EXP
    ),
    "matrix_to_axis_angle": Case(
        matrix_to_axis_angle, "matrix", (3, 3), (3,), from_rotations, (ASIN_OVER,), asin_angle
    ),
    "rotation_6d_to_matrix": Case(
        rotation_6d_to_matrix, "rotation_6d", (6,), (3, 3), rotations_6d_at
    ),
    "matrix_to_rotation_6d": Case(matrix_to_rotation_6d, "matrix", (3, 3), (6,), from_rotations),
}
case_names = pytest.mark.parametrize("name", list(CASES))


def mixed_inputs(case: Case, dtype, generator, n_random: int = 8) -> torch.Tensor:
    """Hard angles (every branch) and random angles in (0, pi), in one batch."""
    angles = case.hard_angles(dtype) + (torch.rand(n_random, generator=generator) * 3).tolist()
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
    n = x.shape[0] // 2 * 2
    two = case.fn(x[:n].reshape(2, n // 2, *case.in_shape))
    assert_close(two.reshape(n, *case.out_shape), to_numpy(batched[:n]), tol)


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


def _bad_shapes(case: Case) -> list[tuple[int, ...]]:
    if case.in_shape == (3, 3):
        return [(3, 4), (4, 3), (3,), (2, 9)]
    n = case.in_shape[0]
    return [(2, n + 1), (), (n, 1)]


@case_names
def test_error_non_tensor(name):
    case = CASES[name]
    good = np.zeros((2, *case.in_shape))
    with pytest.raises(TypeError, match=re.escape(f"{case.arg}: expected a torch.Tensor, got")):
        case.fn(good)
    with pytest.raises(
        TypeError, match=re.escape(f"{case.arg}: expected a torch.Tensor, got list")
    ):
        case.fn(good.tolist())


@case_names
@pytest.mark.parametrize("bad_dtype", [torch.int64, torch.int32, torch.bool])
def test_error_integer_dtype(name, bad_dtype):
    case = CASES[name]
    message = f"{case.arg}: expected a floating-point tensor, got dtype {bad_dtype}"
    with pytest.raises(TypeError, match=re.escape(message)):
        case.fn(torch.zeros((2, *case.in_shape), dtype=bad_dtype))


@case_names
def test_error_wrong_shape(name):
    case = CASES[name]
    for shape in _bad_shapes(case):
        got = "(" + ", ".join(map(str, shape)) + (",)" if len(shape) == 1 else ")")
        message = f"{case.arg}: expected shape {case.spec}, got {got}"
        with pytest.raises(ShapeError, match=re.escape(message)) as info:
            case.fn(torch.zeros(shape))
        assert isinstance(info.value, ValueError)


# ----------------------------------------------------------------------------------------------
# values against scipy
# ----------------------------------------------------------------------------------------------


def test_standardize_quaternion(dtype, tol, device, generator):
    q = torch.randn(64, 4, generator=generator, dtype=dtype).to(device)
    out = standardize_quaternion(q)
    assert torch.all(out[:, 0] >= 0)
    flipped = q[:, 0] < 0
    assert torch.equal(out[~flipped], q[~flipped])
    assert torch.equal(out[flipped], -q[flipped])
    assert torch.equal(standardize_quaternion(out), out)
    unit_q = q / q.norm(dim=-1, keepdim=True)
    ref = scipy_from_quat(unit_q).as_quat(scalar_first=True, canonical=True)
    assert_close(standardize_quaternion(unit_q), ref, tol)
    # w = 0 is already standard (no rotation changes either way)
    q0 = torch.tensor([0.0, -0.6, 0.0, 0.8], dtype=dtype)
    assert torch.equal(standardize_quaternion(q0), q0)


def test_quaternion_to_matrix_matches_scipy_random(dtype, tol, device, generator):
    q = torch.randn(64, 4, generator=generator, dtype=dtype)  # not unit, both signs of w
    assert_close(quaternion_to_matrix(q.to(device)), scipy_from_quat(q).as_matrix(), tol)
    assert_close(quaternion_to_matrix(-q.to(device)), scipy_from_quat(q).as_matrix(), tol)


def test_quaternion_to_matrix_matches_scipy_at_hard_angles(dtype, tol, device, generator):
    q = CASES["quaternion_to_matrix"].build(HARD_ANGLES, dtype, generator)
    assert_close(quaternion_to_matrix(q.to(device)), scipy_from_quat(q).as_matrix(), tol)


def test_quaternion_to_matrix_of_zero_is_identity_with_zero_gradient(dtype, device):
    q = torch.zeros(4, dtype=dtype, device=device, requires_grad=True)
    R = quaternion_to_matrix(q)
    assert torch.equal(R, torch.eye(3, dtype=dtype, device=device))
    (g,) = torch.autograd.grad(R.sum(), q)
    assert torch.equal(g, torch.zeros_like(g))


def test_matrix_to_quaternion_matches_scipy_random(dtype, tol, device, generator):
    R = random_rotations(64, generator=generator, dtype=dtype)
    q = matrix_to_quaternion(R.to(device))
    assert_close(q, scipy_quat(R), tol)
    assert_close(q.norm(dim=-1), np.ones(64), tol)


def test_matrix_to_quaternion_matches_scipy_at_hard_angles(dtype, tol, device, generator):
    angles = np.array([*HARD_ANGLES, 2 * math.pi / 3, 2.0, 3.0])
    R = rotations_at(angles, generator=generator, dtype=dtype)
    q = to_numpy(matrix_to_quaternion(R.to(device)))
    assert np.all(q[:, 0] >= 0)
    assert_close(torch.from_numpy(q), up_to_sign(q, scipy_quat(R), angles == math.pi), tol)


@pytest.mark.parametrize("axis", PI_AXES, ids=[str(a) for a in PI_AXES])
@pytest.mark.parametrize("offset", [1e-6, 0.0], ids=["pi-1e-6", "pi"])
def test_matrix_to_quaternion_near_pi(axis, offset, dtype, tol, device):
    R = so3_exp(unit(axis) * (math.pi - offset)).to(dtype)
    q = to_numpy(matrix_to_quaternion(R.to(device)))
    ref = scipy_quat(R)
    assert q[0] >= 0
    if offset == 0.0:
        ref = up_to_sign(q[None], ref[None], np.array([True]))[0]
    assert_close(torch.from_numpy(q), ref, tol)


def test_axis_angle_to_quaternion_matches_scipy(dtype, tol, device, generator):
    w = random_axis_angles(64, max_angle=3 * math.pi, generator=generator, dtype=dtype)
    q = axis_angle_to_quaternion(w.to(device))
    assert_close(q, Rotation.from_rotvec(to_numpy(w)).as_quat(scalar_first=True), tol)
    # documented: w < 0 past pi (not standardised), still the same rotation
    theta = to_numpy(w.norm(dim=-1))
    past_pi = (theta > math.pi + 1e-3) & (theta < 3 * math.pi - 1e-3)
    assert past_pi.any()
    assert np.all(to_numpy(q[:, 0])[past_pi] < 0)
    assert_close(quaternion_to_matrix(q), Rotation.from_rotvec(to_numpy(w)).as_matrix(), tol)


def test_axis_angle_to_quaternion_at_hard_angles(dtype, tol, device, generator):
    w = mixed_inputs(CASES["axis_angle_to_quaternion"], dtype, generator, n_random=0)
    q = axis_angle_to_quaternion(w.to(device))
    assert_close(q, Rotation.from_rotvec(to_numpy(w)).as_quat(scalar_first=True), tol)


def test_quaternion_to_axis_angle_matches_scipy_random(dtype, tol, device, generator):
    q = torch.randn(64, 4, generator=generator, dtype=dtype)
    w = quaternion_to_axis_angle(q.to(device))
    assert_close(w, scipy_from_quat(q).as_rotvec(), tol)
    assert_close(quaternion_to_axis_angle(-q.to(device)), to_numpy(w), tol)
    assert_close(quaternion_to_axis_angle(3 * q.to(device)), to_numpy(w), tol)


def test_quaternion_to_axis_angle_at_hard_angles(dtype, tol, device, generator):
    case = CASES["quaternion_to_axis_angle"]
    angles = np.array(case.hard_angles(dtype))
    q = case.build(angles.tolist(), dtype, generator)
    w = to_numpy(quaternion_to_axis_angle(q.to(device)))
    ref = up_to_sign(w, scipy_from_quat(q).as_rotvec(), angles == math.pi)
    assert_close(torch.from_numpy(w), ref, tol)


def test_quaternion_to_axis_angle_special_inputs(dtype, device):
    zero = torch.zeros(4, dtype=dtype, device=device, requires_grad=True)
    out = quaternion_to_axis_angle(zero)
    assert torch.equal(out, torch.zeros(3, dtype=dtype, device=device))
    (g,) = torch.autograd.grad(out.sum(), zero)
    assert torch.isfinite(g).all()
    # at pi (w = 0) the sign follows the input's vector part
    q = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, -1.0, 0.0]], dtype=dtype, device=device)
    expected = torch.tensor([[0.0, 0.0, math.pi], [0.0, -math.pi, 0.0]], dtype=F64)
    torch.testing.assert_close(quaternion_to_axis_angle(q).cpu().to(F64), expected)


def test_axis_angle_to_matrix_is_so3_exp_and_matches_scipy(dtype, tol, device, generator):
    w = mixed_inputs(CASES["axis_angle_to_matrix"], dtype, generator).to(device)
    R = axis_angle_to_matrix(w)
    assert torch.equal(R, so3_exp(w))
    assert_close(R, Rotation.from_rotvec(to_numpy(w)).as_matrix(), tol)


def test_matrix_to_axis_angle_is_so3_log_and_matches_scipy(dtype, tol, device, generator):
    case = CASES["matrix_to_axis_angle"]
    angles = np.array(case.hard_angles(dtype) + (torch.rand(8, generator=generator) * 3).tolist())
    R = case.build(angles.tolist(), dtype, generator).to(device)
    w = matrix_to_axis_angle(R)
    assert torch.equal(w, so3_log(R))
    wn = to_numpy(w)
    ref = up_to_sign(wn, Rotation.from_matrix(to_numpy(R)).as_rotvec(), angles == math.pi)
    assert_close(w, ref, tol)


def test_rotation_6d_to_matrix_matches_gram_schmidt(dtype, tol, device, generator):
    x = torch.randn(64, 6, generator=generator, dtype=dtype)
    R = rotation_6d_to_matrix(x.to(device))
    assert_close(R, reference_6d_to_matrix(to_numpy(x)), tol)
    eye = np.broadcast_to(np.eye(3), (64, 3, 3))
    assert_close(R @ R.transpose(-1, -2), eye, tol)
    assert_close(torch.linalg.det(R), np.ones(64), tol)


def test_rotation_6d_round_trip_and_invariances(dtype, tol, device, generator):
    R = random_rotations(32, generator=generator, dtype=dtype).to(device)
    six = matrix_to_rotation_6d(R)
    assert_close(rotation_6d_to_matrix(six), to_numpy(R), tol)
    # scaling a1 and a2 by positive numbers and adding multiples of a1 to a2 changes nothing
    x, R_ref = rotations_6d_with_matrices(HARD_ANGLES, dtype, generator)
    assert_close(rotation_6d_to_matrix(x.to(device)), R_ref.numpy(), tol)
    assert_close(rotation_6d_to_matrix(x.to(device)), reference_6d_to_matrix(to_numpy(x)), tol)


def test_rotation_6d_degenerate_input(dtype, device):
    x = torch.tensor(
        [[0.0, 0.0, 0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 2.0, 0.0, 0.0]], dtype=dtype, device=device
    ).requires_grad_()
    R = rotation_6d_to_matrix(x)
    assert torch.equal(R[0, 0], torch.zeros(3, dtype=dtype, device=device))  # a1 = 0
    assert torch.equal(R[0, 2], torch.zeros(3, dtype=dtype, device=device))
    assert torch.equal(R[1, 1], torch.zeros(3, dtype=dtype, device=device))  # a2 parallel to a1
    (g,) = torch.autograd.grad(R.sum(), x)
    assert torch.isfinite(g).all()


def test_matrix_to_rotation_6d_is_the_first_two_rows(dtype, device, generator):
    R = random_rotations(8, generator=generator, dtype=dtype).to(device)
    six = matrix_to_rotation_6d(R)
    assert torch.equal(six[:, :3], R[:, 0])
    assert torch.equal(six[:, 3:], R[:, 1])
    M = torch.arange(9.0, dtype=dtype).reshape(3, 3)
    assert torch.equal(matrix_to_rotation_6d(M), torch.arange(6.0, dtype=dtype))
    # non-contiguous input
    Rt = R.transpose(-1, -2)
    assert torch.equal(matrix_to_rotation_6d(Rt), Rt[:, :2].reshape(8, 6))


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------

GRADCHECK_ANGLES = [0.0, 1e-8, 0.1, 0.5, 1.0, 2.0, 3.0, math.pi - 1e-3]


def _gradcheck_inputs(name: str, generator) -> torch.Tensor:
    case = CASES[name]
    if name == "standardize_quaternion":  # w away from 0, where the sign flips
        return case.build([0.1, 0.5, 1.0, 2.0, 3.0], F64, generator)
    if name in ("axis_angle_to_quaternion", "axis_angle_to_matrix"):
        angles = [*GRADCHECK_ANGLES, 4.0, 7.0, *threshold_angles(case.series, F64, math.sqrt)]
        return case.build(angles, F64, generator)
    if name == "quaternion_to_axis_angle":  # switch at 2 asin(sqrt(x*)) = 0.136
        return case.build([*GRADCHECK_ANGLES, 0.13, 0.142], F64, generator)
    if name == "matrix_to_axis_angle":  # switches at asin(sqrt(x*)) = 0.068 and pi / 2
        return case.build([0.0, 1e-8, 0.03, 0.065, 0.072, 0.5, 1.2, 1.7, 2.5, 3.0], F64, generator)
    return case.build(GRADCHECK_ANGLES, F64, generator)


@case_names
def test_gradcheck(name, generator):
    x = _gradcheck_inputs(name, generator).requires_grad_()
    assert gradcheck(CASES[name].fn, (x,))


def test_gradcheck_rotation_6d_random(generator):
    x = torch.randn(8, 6, generator=generator, dtype=F64).requires_grad_()
    assert gradcheck(rotation_6d_to_matrix, (x,))
    q = torch.randn(8, 4, generator=generator, dtype=F64).requires_grad_()
    assert gradcheck(quaternion_to_matrix, (q,))
    assert gradcheck(quaternion_to_axis_angle, (q,))


def _singular_inputs(case: Case, dtype, generator) -> torch.Tensor:
    angles = [*SINGULAR_ANGLES, *threshold_angles(case.series, dtype, case.to_angle)]
    parts = [case.build(angles, dtype, generator)]
    for axis in ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (-0.8, 0.36, 0.48)):
        w = unit(axis)[None] * torch.tensor(angles, dtype=F64)[:, None]
        if case.in_shape == (3,):
            parts.append(w.to(dtype))
        elif case.in_shape == (3, 3):
            parts.append(so3_exp(w).to(dtype))
        elif case.in_shape == (4,):
            parts.append(axis_angle_to_quaternion(w).to(dtype))
            parts.append(-axis_angle_to_quaternion(w).to(dtype))
        else:
            parts.append(matrix_to_rotation_6d(so3_exp(w)).to(dtype))
    if case.in_shape == (3, 3):  # exactly symmetric rotations by pi
        a = unit((-0.8, 0.36, 0.48))
        parts.append((2 * torch.outer(a, a) - torch.eye(3, dtype=F64)).to(dtype)[None])
        parts.append(torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=dtype))[None])
    if case.in_shape == (4,):  # exactly w = 0, and the zero quaternion
        parts.append(torch.tensor([[0.0, 0.6, 0.0, -0.8], [0.0, 0.0, 0.0, 0.0]], dtype=dtype))
    return torch.cat(parts)


@case_names
def test_finite_values_and_gradients_at_singular_angles(name, dtype, device, generator):
    case = CASES[name]
    x = _singular_inputs(case, dtype, generator).to(device).requires_grad_()
    out = case.fn(x)
    assert torch.isfinite(out).all()
    (grad,) = torch.autograd.grad(out.sum(), x)
    assert torch.isfinite(grad).all()
    for xi in x.detach():
        xi = xi.clone().requires_grad_()
        (gi,) = torch.autograd.grad(case.fn(xi).sum(), xi)
        assert torch.isfinite(gi).all(), xi


def test_axis_angle_to_quaternion_gradient_at_zero_is_exact(dtype, device):
    """At 0 the derivative of (cos(t/2), sin(t/2) w / t) is (0, I / 2)."""
    w = torch.zeros(3, dtype=dtype, device=device)
    jac = torch.autograd.functional.jacobian(axis_angle_to_quaternion, w)
    expected = torch.cat((torch.zeros(1, 3), 0.5 * torch.eye(3))).to(F64)
    torch.testing.assert_close(jac.cpu().to(F64), expected, atol=0, rtol=0)


def relative_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).flatten(1).norm(dim=-1) / b.flatten(1).norm(dim=-1)


#: angles around both dtypes' switch points and elsewhere, for float32-vs-float64 gradients
DTYPE_ANGLES = [1e-4, 0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.3, 1.6, 2.0, 2.5, 3.0]


@pytest.mark.parametrize(
    "name",
    [
        "axis_angle_to_quaternion",
        "quaternion_to_axis_angle",
        "quaternion_to_matrix",
        "axis_angle_to_matrix",
        "rotation_6d_to_matrix",
        "standardize_quaternion",
    ],
)
def test_float32_gradients_match_float64(name, generator):
    """The per-dtype thresholds keep float32 gradients at float32 accuracy (~eps^(5/6))."""
    case = CASES[name]
    angles = DTYPE_ANGLES + threshold_angles(case.series, torch.float32, case.to_angle)
    x = case.build(angles, torch.float32, generator)
    g32 = weighted_gradient(case.fn, x)
    g64 = weighted_gradient(case.fn, x.to(F64))
    assert relative_error(g32, g64).max() < 2e-5


@pytest.mark.parametrize("name", ["matrix_to_quaternion", "matrix_to_axis_angle"])
def test_float32_riemannian_gradients_match_float64(name, generator):
    """For functions of a rotation, the tangent part of the gradient is dtype-independent."""
    case = CASES[name]
    angles = DTYPE_ANGLES + threshold_angles(case.series, torch.float32, case.to_angle)
    R = case.build(angles, torch.float32, generator)
    R64 = R.to(F64)
    t32 = tangent_part(weighted_gradient(case.fn, R), R64)
    t64 = tangent_part(weighted_gradient(case.fn, R64), R64)
    assert relative_error(t32, t64).max() < 2e-5


def test_matrix_to_quaternion_riemannian_gradient_is_continuous_across_branches():
    """Shepperd's method switches branch where two of 4w^2, 4x^2, 4y^2, 4z^2 tie; the tangent
    part of the gradient must not notice."""
    axis = unit((1.0, 0.2, -0.1))
    # w^2 = x^2: cos(t/2) = a_x sin(t/2)
    t = 2 * math.atan(1 / axis[0].item())
    R = so3_exp(axis[None] * torch.tensor([t * (1 - 1e-7), t * (1 + 1e-7)], dtype=F64)[:, None])
    diag = R.diagonal(dim1=-2, dim2=-1)
    t0, t1 = 1 + diag.sum(-1), 1 + diag[:, 0] - diag[:, 1] - diag[:, 2]
    assert (t0[0] > t1[0]) and (t0[1] < t1[1])  # the two inputs are on different branches
    T = tangent_part(weighted_gradient(matrix_to_quaternion, R), R)
    assert relative_error(T[:1], T[1:]).item() < 1e-5


# ----------------------------------------------------------------------------------------------
# properties (hypothesis, the "ci" profile from conftest)
# ----------------------------------------------------------------------------------------------

quaternions = hnp.arrays(np.float64, (4,), elements=st.floats(-1.0, 1.0))
below_pi = hnp.arrays(np.float64, (3,), elements=st.floats(-1.8, 1.8))  # norm < 3.12 < pi
sixes = hnp.arrays(np.float64, (6,), elements=st.floats(-2.0, 2.0))
EXACT = {"atol": 1e-12, "rtol": 0.0}


@given(quaternions)
def test_property_quaternion_matrix_round_trip(q):
    assume(np.linalg.norm(q) > 0.1)
    q_t = torch.from_numpy(q)
    R = quaternion_to_matrix(q_t)
    torch.testing.assert_close(R, torch.from_numpy(scipy_from_quat(q_t).as_matrix()[0]), **EXACT)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64), **EXACT)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)
    back = matrix_to_quaternion(R)
    assert back[0] >= 0
    expected = standardize_quaternion(q_t / q_t.norm())
    if abs(expected[0]) < 1e-6:  # w ~ 0: the sign of the vector part is a convention
        expected = expected * torch.sign((expected * back).sum())
    torch.testing.assert_close(back, expected, **EXACT)


@given(quaternions)
def test_property_quaternion_axis_angle_round_trip(q):
    assume(np.linalg.norm(q) > 0.1)
    q_t = torch.from_numpy(q)
    w = quaternion_to_axis_angle(q_t)
    assert w.norm().item() <= math.pi + 1e-12
    torch.testing.assert_close(
        axis_angle_to_quaternion(w), standardize_quaternion(q_t / q_t.norm())
    )
    ref = Rotation.from_quat(q, scalar_first=True).as_matrix()
    torch.testing.assert_close(so3_exp(w), torch.from_numpy(ref), **EXACT)


@given(below_pi)
def test_property_axis_angle_quaternion_round_trip(w):
    w_t = torch.from_numpy(w)
    q = axis_angle_to_quaternion(w_t)
    torch.testing.assert_close(q.norm(), torch.tensor(1.0, dtype=F64), **EXACT)
    torch.testing.assert_close(quaternion_to_axis_angle(q), w_t, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(matrix_to_quaternion(axis_angle_to_matrix(w_t)), q, **EXACT)
    torch.testing.assert_close(quaternion_to_matrix(q), axis_angle_to_matrix(w_t), **EXACT)


@given(sixes)
def test_property_rotation_6d(x):
    a1, a2 = x[:3], x[3:]
    assume(np.linalg.norm(a1) > 0.1)
    assume(np.linalg.norm(np.cross(a1, a2)) > 0.1 * np.linalg.norm(a1))
    R = rotation_6d_to_matrix(torch.from_numpy(x))
    torch.testing.assert_close(R, torch.from_numpy(reference_6d_to_matrix(x)), **EXACT)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64), **EXACT)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, **EXACT)
