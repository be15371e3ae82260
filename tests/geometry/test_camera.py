"""Tests for ttp.geometry.camera.WeakPerspectiveCamera.

Reference: the weak-perspective formula of docs/conventions.rst written out in numpy (float64),
``u = s (R X)_xy + t`` and ``depth = s (R X)_z``, and CMR's quaternion flip ``(w, x, -y, -z)``
for the mirrored camera.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from builders import random_rotations
from hypothesis import given
from hypothesis import strategies as st

from ttp.geometry import (
    ShapeError,
    WeakPerspectiveCamera,
    quaternion_to_matrix,
)

FLIP = (-1.0, 1.0, 1.0)


def make_camera(
    batch: int,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
) -> WeakPerspectiveCamera:
    """B random cameras: uniform rotations, translations ~ N(0, 1), scales in [0.5, 2.5)."""
    rotation = random_rotations(batch, generator=generator, dtype=dtype)
    translation = torch.randn(batch, 2, generator=generator, dtype=dtype)
    scale = 0.5 + 2.0 * torch.rand(batch, generator=generator, dtype=dtype)
    return WeakPerspectiveCamera(rotation.to(device), translation.to(device), scale.to(device))


def random_points(
    batch: int, n: int, *, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    return torch.randn(batch, n, 3, generator=generator, dtype=dtype)


def numpy_reference(cam: WeakPerspectiveCamera, points: torch.Tensor):
    """(u (B, N, 2), depth (B, N)) by the documented formula, float64, one camera at a time."""
    R = cam.rotation.detach().cpu().double().numpy()
    t = cam.translation.detach().cpu().double().numpy()
    s = cam.scale.detach().cpu().double().numpy()
    X = points.detach().cpu().double().numpy()
    us, depths = [], []
    for b in range(R.shape[0]):
        rotated = X[b] @ R[b].T  # rows: (R x)^T
        us.append(s[b] * rotated[:, :2] + t[b])
        depths.append(s[b] * rotated[:, 2])
    return np.stack(us), np.stack(depths)


# ---------------------------------------------------------------------------------------------
# values


def test_docstring_example_values():
    cam = WeakPerspectiveCamera(torch.eye(3)[None], torch.zeros(1, 2), torch.ones(1))
    X = torch.tensor([[[0.5, -0.25, 2.0]]])
    torch.testing.assert_close(cam.project(X), torch.tensor([[[0.5, -0.25]]]))
    torch.testing.assert_close(cam.depth(X), torch.tensor([[2.0]]))
    assert cam.batch_size == 1


def test_explicit_small_camera():
    # R = rotation by 90 degrees about z: (x, y, z) -> (-y, x, z); s = 2, t = (0.1, -0.3)
    R = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    cam = WeakPerspectiveCamera(
        R, torch.tensor([[0.1, -0.3]], dtype=torch.float64), torch.tensor([2.0], dtype=R.dtype)
    )
    X = torch.tensor([[[1.0, 2.0, 3.0], [0.0, 0.0, -1.0]]], dtype=torch.float64)
    expected_u = torch.tensor([[[2 * -2.0 + 0.1, 2 * 1.0 - 0.3], [0.1, -0.3]]], dtype=R.dtype)
    torch.testing.assert_close(cam.project(X), expected_u)
    torch.testing.assert_close(cam.depth(X), torch.tensor([[6.0, -2.0]], dtype=R.dtype))


def test_project_depth_transform_against_numpy(dtype, tol, device, generator):
    cam = make_camera(4, generator=generator, dtype=dtype, device=device)
    X = random_points(4, 7, generator=generator, dtype=dtype).to(device)
    u_ref, d_ref = numpy_reference(cam, X)

    u, d, ud = cam.project(X), cam.depth(X), cam.transform_points(X)
    assert u.shape == (4, 7, 2) and d.shape == (4, 7) and ud.shape == (4, 7, 3)
    for out in (u, d, ud):
        assert out.dtype == dtype and out.device == device
    # values are O(10): scale the absolute tolerance accordingly
    atol = 10 * tol["atol"]
    np.testing.assert_allclose(u.cpu().double().numpy(), u_ref, atol=atol, rtol=tol["rtol"])
    np.testing.assert_allclose(d.cpu().double().numpy(), d_ref, atol=atol, rtol=tol["rtol"])
    torch.testing.assert_close(ud[..., :2], u, atol=atol, rtol=tol["rtol"])
    torch.testing.assert_close(ud[..., 2], d, atol=atol, rtol=tol["rtol"])


def test_non_orthonormal_matrix_follows_the_same_formula(generator):
    # the camera is linear in R; nothing in it assumes orthonormality (check=False allows it)
    R = torch.randn(2, 3, 3, generator=generator, dtype=torch.float64)
    cam = WeakPerspectiveCamera(
        R,
        torch.randn(2, 2, generator=generator, dtype=torch.float64),
        torch.tensor([0.7, -1.3], dtype=torch.float64),
        check=False,
    )
    X = random_points(2, 5, generator=generator)
    u_ref, d_ref = numpy_reference(cam, X)
    np.testing.assert_allclose(cam.project(X).numpy(), u_ref, atol=1e-12, rtol=1e-12)
    np.testing.assert_allclose(cam.depth(X).numpy(), d_ref, atol=1e-12, rtol=1e-12)


def test_batched_equals_looped(generator):
    cam = make_camera(3, generator=generator)
    X = random_points(3, 6, generator=generator)
    for method in ("project", "depth", "transform_points"):
        batched = getattr(cam, method)(X)
        for b in range(3):
            single = WeakPerspectiveCamera(
                cam.rotation[b : b + 1], cam.translation[b : b + 1], cam.scale[b : b + 1]
            )
            torch.testing.assert_close(batched[b : b + 1], getattr(single, method)(X[b : b + 1]))


def test_empty_point_set(generator):
    cam = make_camera(2, generator=generator)
    X = torch.zeros(2, 0, 3, dtype=torch.float64)
    assert cam.project(X).shape == (2, 0, 2)
    assert cam.depth(X).shape == (2, 0)
    assert cam.transform_points(X).shape == (2, 0, 3)


def test_camera_looks_along_plus_z():
    # identity camera: a point further along +z has larger depth (farther)
    cam = WeakPerspectiveCamera(
        torch.eye(3)[None].double(), torch.zeros(1, 2).double(), torch.ones(1).double()
    )
    d = cam.depth(torch.tensor([[[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]], dtype=torch.float64))
    assert d[0, 0] < d[0, 1]


# ---------------------------------------------------------------------------------------------
# frozen dataclass


@pytest.mark.parametrize("field", ["rotation", "translation", "scale"])
def test_frozen(field, generator):
    cam = make_camera(2, generator=generator)
    before = getattr(cam, field).clone()
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(cam, field, torch.zeros_like(before))
    torch.testing.assert_close(getattr(cam, field), before)


# ---------------------------------------------------------------------------------------------
# mirror


def test_mirror_flips_the_image(dtype, tol, generator):
    cam = make_camera(5, generator=generator, dtype=dtype)
    X = random_points(5, 9, generator=generator, dtype=dtype)
    p = torch.tensor(FLIP, dtype=dtype)
    mirrored = cam.mirror()
    atol = 10 * tol["atol"]
    torch.testing.assert_close(
        mirrored.project(X * p), cam.project(X) * p[:2], atol=atol, rtol=tol["rtol"]
    )
    # depth is unchanged: the mirror acts within the image plane
    torch.testing.assert_close(mirrored.depth(X * p), cam.depth(X), atol=atol, rtol=tol["rtol"])
    # translation x flipped, scale kept
    torch.testing.assert_close(mirrored.translation, cam.translation * p[:2])
    torch.testing.assert_close(mirrored.scale, cam.scale)
    assert mirrored.rotation.dtype == dtype


def test_mirror_is_not_the_identity(generator):
    cam = make_camera(3, generator=generator)
    mirrored = cam.mirror()
    assert not torch.allclose(mirrored.rotation, cam.rotation)
    assert not torch.allclose(mirrored.translation, cam.translation)


def test_mirror_twice_is_identity(generator):
    cam = make_camera(6, generator=generator)
    twice = cam.mirror().mirror()
    # multiplications by +-1 only: exact
    torch.testing.assert_close(twice.rotation, cam.rotation, atol=0, rtol=0)
    torch.testing.assert_close(twice.translation, cam.translation, atol=0, rtol=0)
    torch.testing.assert_close(twice.scale, cam.scale, atol=0, rtol=0)


def test_mirror_rotation_in_so3(generator):
    cam = make_camera(8, generator=generator)
    R = cam.mirror().rotation
    eye = torch.eye(3, dtype=R.dtype).expand(8, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(8, dtype=R.dtype))


def test_mirror_is_the_cmr_quaternion_flip(generator):
    cam = make_camera(8, generator=generator)
    packed = cam.to_packed()
    flipped = packed.clone()
    flipped[:, 1] = -flipped[:, 1]  # tx
    flipped[:, 5:] = -flipped[:, 5:]  # (w, x, y, z) -> (w, x, -y, -z)
    torch.testing.assert_close(cam.mirror().to_packed(), flipped, atol=1e-12, rtol=1e-12)
    # and from the other side: the flipped quaternion builds the mirrored rotation
    torch.testing.assert_close(
        WeakPerspectiveCamera.from_packed(flipped).rotation, cam.mirror().rotation
    )


@given(seed=st.integers(0, 2**31 - 1))
def test_mirror_property(seed):
    g = torch.Generator().manual_seed(seed)
    cam = make_camera(2, generator=g)
    X = random_points(2, 4, generator=g)
    p = torch.tensor(FLIP, dtype=torch.float64)
    torch.testing.assert_close(cam.mirror().project(X * p), cam.project(X) * p[:2])
    torch.testing.assert_close(
        torch.linalg.det(cam.mirror().rotation), torch.ones(2, dtype=torch.float64)
    )


# ---------------------------------------------------------------------------------------------
# packed form


def test_packed_order():
    theta = 0.7  # rotation about z: q = (cos(theta/2), 0, 0, sin(theta/2))
    c, s = math.cos(theta), math.sin(theta)
    R = torch.tensor([[[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    cam = WeakPerspectiveCamera(
        R, torch.tensor([[0.25, -0.5]], dtype=torch.float64), torch.tensor([1.5], dtype=R.dtype)
    )
    expected = torch.tensor(
        [[1.5, 0.25, -0.5, math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]],
        dtype=torch.float64,
    )
    torch.testing.assert_close(cam.to_packed(), expected, atol=1e-12, rtol=0)


def test_from_packed_docstring_example():
    packed = torch.tensor([[2.0, 0.1, -0.2, 1.0, 0.0, 0.0, 0.0]])
    cam = WeakPerspectiveCamera.from_packed(packed)
    torch.testing.assert_close(cam.rotation, torch.eye(3)[None])
    torch.testing.assert_close(cam.translation, torch.tensor([[0.1, -0.2]]))
    torch.testing.assert_close(cam.scale, torch.tensor([2.0]))
    torch.testing.assert_close(cam.to_packed(), packed)


def test_packed_round_trip_from_camera(dtype, tol, generator):
    cam = make_camera(6, generator=generator, dtype=dtype)
    packed = cam.to_packed()
    assert packed.shape == (6, 7) and packed.dtype == dtype
    assert (packed[:, 3] >= 0).all()
    torch.testing.assert_close(packed[:, 3:].norm(dim=-1), torch.ones(6, dtype=dtype), **tol)
    back = WeakPerspectiveCamera.from_packed(packed)
    atol = 10 * tol["atol"]
    torch.testing.assert_close(back.rotation, cam.rotation, atol=atol, rtol=tol["rtol"])
    torch.testing.assert_close(back.translation, cam.translation, **tol)
    torch.testing.assert_close(back.scale, cam.scale, **tol)


def test_packed_round_trip_non_unit_quaternion(generator):
    q = torch.randn(5, 4, generator=generator, dtype=torch.float64)
    q[:2, 0] = -q[:2, 0].abs()  # some with w < 0: standardised on the way out
    lengths = torch.tensor([0.3, 1.0, 2.5, 7.0, 0.05], dtype=torch.float64)
    q_raw = q * lengths[:, None] / q.norm(dim=-1, keepdim=True)
    packed = torch.cat(
        (
            torch.rand(5, 1, generator=generator, dtype=torch.float64) + 0.5,
            torch.randn(5, 2, generator=generator, dtype=torch.float64),
            q_raw,
        ),
        dim=-1,
    )
    cam = WeakPerspectiveCamera.from_packed(packed)
    unit = q_raw / q_raw.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(cam.rotation, quaternion_to_matrix(unit))
    det = torch.linalg.det(cam.rotation)
    torch.testing.assert_close(det, torch.ones(5, dtype=torch.float64))
    standard = unit * torch.where(unit[:, :1] < 0, -1.0, 1.0)
    out = cam.to_packed()
    torch.testing.assert_close(out[:, :3], packed[:, :3])
    torch.testing.assert_close(out[:, 3:], standard, atol=1e-12, rtol=1e-12)


@given(seed=st.integers(0, 2**31 - 1))
def test_packed_round_trip_property(seed):
    g = torch.Generator().manual_seed(seed)
    cam = make_camera(3, generator=g)
    back = WeakPerspectiveCamera.from_packed(cam.to_packed())
    torch.testing.assert_close(back.rotation, cam.rotation, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(back.translation, cam.translation)
    torch.testing.assert_close(back.scale, cam.scale)


@pytest.mark.parametrize("shape", [(2, 6), (2, 8), (7,), (1, 2, 7)])
def test_from_packed_shape_error(shape):
    with pytest.raises(ShapeError, match=r"packed: expected shape \(B, 7\)") as info:
        WeakPerspectiveCamera.from_packed(torch.zeros(shape))
    assert str(tuple(shape)) in str(info.value)


def test_from_packed_type_errors():
    with pytest.raises(TypeError, match=r"packed: expected a torch\.Tensor, got list"):
        WeakPerspectiveCamera.from_packed([[1.0, 0, 0, 1, 0, 0, 0]])
    with pytest.raises(TypeError, match="packed: expected a floating-point tensor"):
        WeakPerspectiveCamera.from_packed(torch.zeros(1, 7, dtype=torch.int64))


# ---------------------------------------------------------------------------------------------
# gradients


def _leaf_camera(generator: torch.Generator, batch: int = 2):
    cam = make_camera(batch, generator=generator)
    R = cam.rotation.clone().requires_grad_(True)
    t = cam.translation.clone().requires_grad_(True)
    s = cam.scale.clone().requires_grad_(True)
    X = random_points(batch, 4, generator=generator).requires_grad_(True)
    return R, t, s, X


@pytest.mark.parametrize("method", ["project", "depth", "transform_points"])
def test_gradcheck(method, generator):
    R, t, s, X = _leaf_camera(generator)

    def fn(R, t, s, X):
        return getattr(WeakPerspectiveCamera(R, t, s), method)(X)

    assert torch.autograd.gradcheck(fn, (R, t, s, X))
    assert torch.autograd.gradgradcheck(fn, (R, t, s, X))


def test_gradcheck_mirror_and_from_packed(generator):
    R, t, s, X = _leaf_camera(generator)
    assert torch.autograd.gradcheck(
        lambda R, t, s, X: WeakPerspectiveCamera(R, t, s).mirror().project(X), (R, t, s, X)
    )
    packed = WeakPerspectiveCamera(R, t, s).to_packed().detach()
    packed[:, 3:] *= 1.7  # non-unit quaternion
    packed.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p, X: WeakPerspectiveCamera.from_packed(p).transform_points(X), (packed, X)
    )


def test_gradients_reach_every_field(dtype, generator):
    cam = make_camera(3, generator=generator, dtype=dtype)
    R = cam.rotation.clone().requires_grad_(True)
    t = cam.translation.clone().requires_grad_(True)
    s = cam.scale.clone().requires_grad_(True)
    X = random_points(3, 5, generator=generator, dtype=dtype).requires_grad_(True)
    cam = WeakPerspectiveCamera(R, t, s)
    w = torch.randn(3, 5, 3, generator=generator, dtype=dtype)
    (cam.transform_points(X) * w).sum().backward()
    for name, leaf in (("rotation", R), ("translation", t), ("scale", s), ("points", X)):
        assert leaf.grad is not None, name
        assert leaf.grad.dtype == dtype
        assert torch.isfinite(leaf.grad).all(), name
        assert leaf.grad.abs().sum() > 0, name
    # analytic: d/dt of sum(w * u) is the sum of w over the points
    torch.testing.assert_close(t.grad, w[..., :2].sum(1))


def test_to_packed_gradient(generator):
    cam = make_camera(2, generator=generator)
    R = cam.rotation.clone().requires_grad_(True)
    packed = WeakPerspectiveCamera(R, cam.translation, cam.scale).to_packed()
    packed[:, 3:].sum().backward()
    assert R.grad is not None and torch.isfinite(R.grad).all() and R.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------
# constructor errors


def _good(batch: int = 2):
    return torch.eye(3).expand(batch, 3, 3).clone(), torch.zeros(batch, 2), torch.ones(batch)


def test_shape_error_is_a_value_error():
    assert issubclass(ShapeError, ValueError)
    R, t, _ = _good()
    with pytest.raises(ValueError):
        WeakPerspectiveCamera(R, t, torch.ones(3))


@pytest.mark.parametrize(
    ("rotation", "translation", "scale", "pattern"),
    [
        # mismatched B
        ((2, 3, 3), (3, 2), (2,), r"translation: expected shape \(B, 2\) with B=2, got \(3, 2\)"),
        ((2, 3, 3), (2, 2), (3,), r"scale: expected shape \(B,\) with B=2, got \(3,\)"),
        ((1, 3, 3), (4, 2), (4,), r"translation: expected shape \(B, 2\) with B=1, got \(4, 2\)"),
        # wrong shapes
        ((2, 3, 4), (2, 2), (2,), r"rotation: expected shape \(B, 3, 3\), got \(2, 3, 4\)"),
        ((3, 3), (1, 2), (1,), r"rotation: expected shape \(B, 3, 3\), got \(3, 3\)"),
        ((2, 2, 3), (2, 2), (2,), r"rotation: expected shape \(B, 3, 3\), got \(2, 2, 3\)"),
        ((1, 2, 3, 3), (2, 2), (2,), r"rotation: expected shape \(B, 3, 3\), got \(1, 2, 3, 3\)"),
        ((2, 3, 3), (2, 3), (2,), r"translation: expected shape \(B, 2\) with B=2, got \(2, 3\)"),
        ((2, 3, 3), (2,), (2,), r"translation: expected shape \(B, 2\) with B=2, got \(2,\)"),
    ],
)
def test_constructor_shape_errors(rotation, translation, scale, pattern):
    with pytest.raises(ShapeError, match=pattern):
        WeakPerspectiveCamera(torch.zeros(rotation), torch.zeros(translation), torch.zeros(scale))


@pytest.mark.parametrize("field", ["translation", "scale"])
def test_constructor_mixed_dtype(field):
    R, t, s = _good()
    kwargs = {"rotation": R, "translation": t, "scale": s}
    kwargs[field] = kwargs[field].double()
    with pytest.raises(TypeError, match=rf"{field}: expected dtype torch.float32 .*like rotation"):
        WeakPerspectiveCamera(**kwargs)
    with pytest.raises(TypeError, match=r"got torch\.float64"):
        WeakPerspectiveCamera(**kwargs)


def test_constructor_mixed_dtype_rotation_float64():
    R, t, s = _good()
    with pytest.raises(TypeError, match=r"translation: expected dtype torch.float64"):
        WeakPerspectiveCamera(R.double(), t, s)


@pytest.mark.parametrize("field", ["translation", "scale"])
def test_constructor_mixed_device(field):
    # the meta device stands in for a second device on a CPU-only machine
    R, t, s = _good()
    kwargs = {"rotation": R, "translation": t, "scale": s}
    kwargs[field] = kwargs[field].to("meta")
    with pytest.raises(TypeError, match=rf"{field}: expected dtype .* on cpu .* got .* on meta"):
        WeakPerspectiveCamera(**kwargs)


@pytest.mark.parametrize(
    ("field", "value", "type_name"),
    [
        ("rotation", np.eye(3)[None], "ndarray"),
        ("rotation", [[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]], "list"),
        ("translation", [[0.0, 0.0], [0.0, 0.0]], "list"),
        ("scale", None, "NoneType"),
    ],
)
def test_constructor_non_tensor(field, value, type_name):
    R, t, s = _good()
    kwargs = {"rotation": R, "translation": t, "scale": s}
    kwargs[field] = value
    with pytest.raises(TypeError, match=rf"{field}: expected a torch\.Tensor, got {type_name}"):
        WeakPerspectiveCamera(**kwargs)


@pytest.mark.parametrize("field", ["rotation", "translation", "scale"])
@pytest.mark.parametrize("bad_dtype", [torch.int64, torch.bool])
def test_constructor_non_floating(field, bad_dtype):
    R, t, s = _good()
    kwargs = {"rotation": R, "translation": t, "scale": s}
    kwargs[field] = kwargs[field].to(bad_dtype)
    with pytest.raises(TypeError, match=rf"{field}: expected a floating-point tensor"):
        WeakPerspectiveCamera(**kwargs)


# ---------------------------------------------------------------------------------------------
# point errors


@pytest.mark.parametrize("method", ["project", "depth", "transform_points"])
@pytest.mark.parametrize(
    ("shape", "pattern"),
    [
        ((3, 4, 3), r"points: expected shape \(B, \*, 3\) with B=2, got \(3, 4, 3\)"),
        ((1, 4, 3), r"points: expected shape \(B, \*, 3\) with B=2, got \(1, 4, 3\)"),
        ((2, 4, 2), r"points: expected shape \(B, \*, 3\) with B=2, got \(2, 4, 2\)"),
        ((1, 2, 4, 3), r"points: expected shape \(B, \*, 3\) with B=2, got \(1, 2, 4, 3\)"),
    ],
)
def test_points_shape_errors(method, shape, pattern):
    cam = WeakPerspectiveCamera(*_good(2))
    with pytest.raises(ShapeError, match=pattern):
        getattr(cam, method)(torch.zeros(shape))


@pytest.mark.parametrize("method", ["project", "depth", "transform_points"])
def test_points_type_errors(method):
    cam = WeakPerspectiveCamera(*_good(2))
    with pytest.raises(TypeError, match=r"points: expected a torch\.Tensor, got ndarray"):
        getattr(cam, method)(np.zeros((2, 4, 3)))
    with pytest.raises(TypeError, match="points: expected a floating-point tensor"):
        getattr(cam, method)(torch.zeros(2, 4, 3, dtype=torch.int64))


@pytest.mark.parametrize("method", ["project", "depth", "transform_points"])
def test_points_dtype_mismatch(method):
    # STYLE.md: every public entry checks dtype and raises a TypeError naming the argument;
    # float64 points on a float32 camera must not reach the matmul
    cam = WeakPerspectiveCamera(*_good(2))
    with pytest.raises(TypeError, match="points"):
        getattr(cam, method)(torch.zeros(2, 4, 3, dtype=torch.float64))


# ---------------------------------------------------------------------------------------------
# detach / to / dtype and device


def test_detach(generator):
    cam = make_camera(2, generator=generator)
    R = cam.rotation.clone().requires_grad_(True)
    live = WeakPerspectiveCamera(R, cam.translation * 1.0, cam.scale * 1.0)
    dead = live.detach()
    assert isinstance(dead, WeakPerspectiveCamera)
    assert live.rotation.requires_grad
    for field in ("rotation", "translation", "scale"):
        assert not getattr(dead, field).requires_grad
        torch.testing.assert_close(getattr(dead, field), getattr(live, field), atol=0, rtol=0)
    X = random_points(2, 3, generator=generator)
    assert not dead.project(X).requires_grad
    assert live.project(X).requires_grad


def test_to_dtype(generator):
    cam = make_camera(2, generator=generator, dtype=torch.float64)
    cam32 = cam.to(dtype=torch.float32)
    for field in ("rotation", "translation", "scale"):
        assert getattr(cam32, field).dtype == torch.float32
        torch.testing.assert_close(getattr(cam32, field).double(), getattr(cam, field))
    X = random_points(2, 3, generator=generator, dtype=torch.float32)
    assert cam32.project(X).dtype == torch.float32
    back = cam32.to(dtype=torch.float64)
    assert back.scale.dtype == torch.float64
    # to() still validates: an integer dtype is refused
    with pytest.raises(TypeError, match="rotation: expected a floating-point tensor"):
        cam.to(dtype=torch.int32)


def test_to_device(device, generator):
    cam = make_camera(2, generator=generator).to(device=device)
    for field in ("rotation", "translation", "scale"):
        assert getattr(cam, field).device == device
    X = random_points(2, 3, generator=generator).to(device)
    assert cam.project(X).device == device
    assert cam.mirror().rotation.device == device
    assert cam.to_packed().device == device
    meta = cam.to(device="meta")
    assert meta.rotation.device.type == "meta" and meta.scale.device.type == "meta"
    assert meta.rotation.dtype == torch.float64


# ---------------------------------------------------------------------------------------------
# the forms users have: numbers and (B, 1) scales, one point set for every camera, indexing,
# and cameras built from a viewing direction


@pytest.mark.parametrize(
    "scale",
    [2.0, 2, np.float32(2.0), np.float64(2.0), torch.tensor(2.0), torch.full((3, 1), 2.0)],
    ids=["float", "int", "np.float32", "np.float64", "0-d", "(B,1)"],
)
def test_scale_forms_are_stored_as_b(scale):
    R, t, _ = _good(3)
    cam = WeakPerspectiveCamera(R, t, scale)
    assert cam.scale.shape == (3,) and cam.scale.dtype == R.dtype
    torch.testing.assert_close(cam.scale, torch.full((3,), 2.0))


def test_scale_bool_is_rejected():
    R, t, _ = _good(2)
    with pytest.raises(TypeError, match=r"scale: expected a torch\.Tensor, got bool"):
        WeakPerspectiveCamera(R, t, True)


@pytest.mark.parametrize("method", ["project", "depth", "transform_points"])
def test_one_point_set_is_seen_by_every_camera(method, generator):
    cam = make_camera(3, generator=generator)
    points = torch.randn(7, 3, generator=generator, dtype=cam.rotation.dtype)
    shared = getattr(cam, method)(points)
    expanded = getattr(cam, method)(points.expand(3, 7, 3))
    torch.testing.assert_close(shared, expanded)


def test_len_and_indexing(generator):
    cam = make_camera(4, generator=generator)
    assert len(cam) == 4
    for index in (1, -1, slice(1, 3), [0, 2], torch.tensor([True, False, True, True])):
        sub = cam[index]
        rows = torch.arange(4)[
            index if not isinstance(index, int) else slice(index % 4, index % 4 + 1)
        ]
        torch.testing.assert_close(sub.rotation, cam.rotation[rows], rtol=0, atol=0)
        torch.testing.assert_close(sub.translation, cam.translation[rows], rtol=0, atol=0)
        torch.testing.assert_close(sub.scale, cam.scale[rows], rtol=0, atol=0)
    with pytest.raises(IndexError, match=r"index: 4 out of range for 4 cameras"):
        cam[4]


def test_look_at_against_the_definition(generator):
    """The viewing axis is -eye, image up (-y) the part of up orthogonal to it, x = y cross z:
    checked on random directions against the rows written out in numpy."""
    eye = torch.randn(16, 3, generator=generator, dtype=torch.float64)
    up = torch.randn(3, generator=generator, dtype=torch.float64)
    cam = WeakPerspectiveCamera.look_at(eye, up, scale=0.5)
    e, u = eye.numpy(), up.numpy()
    z = -e / np.linalg.norm(e, axis=1, keepdims=True)
    y = -(u - (z @ u)[:, None] * z)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = np.cross(y, z)
    np.testing.assert_allclose(cam.rotation.numpy(), np.stack((x, y, z), axis=1), atol=1e-12)
    np.testing.assert_allclose(torch.linalg.det(cam.rotation).numpy(), 1.0, atol=1e-12)
    # the up vector projects to image up, the viewing direction to the image centre
    assert (cam.project(up[None])[..., 1] < 0).all()
    centre = cam.project(eye[:, None])
    torch.testing.assert_close(centre, torch.zeros_like(centre), atol=1e-12, rtol=0)


@pytest.mark.parametrize("eye", [[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0]])
def test_look_at_degenerate_directions(eye):
    with pytest.raises(ValueError, match=r"eye: expected non-zero directions not parallel to up"):
        WeakPerspectiveCamera.look_at(torch.tensor(eye))


def test_from_view_azimuth_and_elevation():
    """Azimuth 0 sees the object's -y side with +x to the right; azimuth 90 puts the camera
    on +x, so +y is to the right; elevation 90 - epsilon looks down on +z."""
    cam = WeakPerspectiveCamera.from_view(
        torch.tensor([0.0, 90.0, 0.0], dtype=torch.float64),
        torch.tensor([0.0, 0.0, 89.0], dtype=torch.float64),
    )
    axes = torch.eye(3, dtype=torch.float64)
    u = cam.project(axes)  # (3 cameras, 3 axes, 2)
    torch.testing.assert_close(u[0], torch.tensor([[1.0, 0], [0, 0], [0, -1]], dtype=torch.float64))
    torch.testing.assert_close(u[1], torch.tensor([[0.0, 0], [1, 0], [0, -1]], dtype=torch.float64))
    depth = cam.depth(axes)
    assert depth[2, 2] < -0.99  # +z points at the camera from above: nearest
    assert WeakPerspectiveCamera.from_view(30.0).rotation.dtype == torch.get_default_dtype()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("rotation", torch.diag(torch.tensor([1.0, 1.0, -1.0]))[None], "reflection"),
        ("rotation", 2 * torch.eye(3)[None], "orthonormal"),
        ("rotation", torch.full((1, 3, 3), float("nan")), "finite"),
        ("translation", torch.tensor([[0.0, float("inf")]]), "finite"),
        ("scale", torch.tensor([0.0]), "positive"),
        ("scale", torch.tensor([-1.0]), "positive"),
        ("scale", torch.tensor([float("nan")]), "finite"),
    ],
)
def test_camera_values_are_checked(field, value, message):
    parts = {
        "rotation": torch.eye(3)[None],
        "translation": torch.zeros(1, 2),
        "scale": torch.ones(1),
    }
    parts[field] = value
    with pytest.raises(ValueError, match=f"{field}: expected.*{message}"):
        WeakPerspectiveCamera(**parts)
    WeakPerspectiveCamera(**parts, check=False)  # the library's own cameras skip the check
