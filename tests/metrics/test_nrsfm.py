"""Tests for ``ttp.metrics.nrsfm``: the NR-SfM e3D and the ``3F x P`` layout helpers.

References: the published PTA numbers recomputed from the ``Shat`` shipped with the Akhter et al.
sequences (``shared/data/README.md``), and a numpy twin of the protocol written on the ``3F x P``
matrices with ``scipy.linalg.orthogonal_procrustes`` and explicit loops over frames.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
import torch
from builders import random_rotations
from scipy.linalg import orthogonal_procrustes

from ttp.geometry import ShapeError
from ttp.metrics import nrsfm_error, stack_frames, unstack_frames

F64 = torch.float64

#: e3D of Akhter et al.'s own PTA reconstruction (Shat / scale), shared/data/README.md
PTA_E3D = {"drink": 0.0249, "pickup": 0.2222, "yoga": 0.1483, "stretch": 0.1087, "dance": 0.3137}


def sequence(frames=6, points=9, *, dtype=F64, seed=0):
    """(F, P, 3) a random non-rigid sequence: a base shape plus per-frame noise and offsets."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(points, 3, generator=g, dtype=F64) * torch.tensor([1.0, 0.7, 0.4], dtype=F64)
    shapes = base + 0.2 * torch.randn(frames, points, 3, generator=g, dtype=F64)
    shapes = shapes + torch.randn(frames, 1, 3, generator=g, dtype=F64)
    return shapes.to(dtype)


def e3d_reference(shat: np.ndarray, s: np.ndarray) -> float:
    """The protocol on 3F x P matrices, frame by frame, with scipy's orthogonal Procrustes."""
    frames = s.shape[0] // 3
    shat = shat.astype(np.float64).copy()
    s = s.astype(np.float64).copy()
    for f in range(frames):
        rows = slice(3 * f, 3 * f + 3)
        shat[rows] -= shat[rows].mean(axis=1, keepdims=True)
        s[rows] -= s[rows].mean(axis=1, keepdims=True)
    scale = s.std(axis=1, ddof=0).mean()
    shat, s = shat / scale, s / scale
    xs = np.concatenate([shat[3 * f : 3 * f + 3].T for f in range(frames)])  # (F P, 3)
    ys = np.concatenate([s[3 * f : 3 * f + 3].T for f in range(frames)])
    q, _ = orthogonal_procrustes(xs, ys)
    errors = [np.linalg.norm(xs[i] @ q - ys[i]) for i in range(xs.shape[0])]
    return float(np.mean(errors))


def assert_zero(value, dtype):
    assert value.shape == ()
    assert abs(float(value)) < 100 * torch.finfo(dtype).eps


# ----------------------------------------------------------------------------------------------
# the published numbers on the real sequences
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PTA_E3D))
def test_pta_numbers_on_the_benchmark_sequences(shared_data, name, dtype):
    data = scipy.io.loadmat(shared_data / "nrsfm" / f"{name}.mat")
    gt = torch.from_numpy(data["S"]).to(dtype)
    shat = (torch.from_numpy(data["Shat"]) / float(data["scale"].squeeze())).to(dtype)
    error = nrsfm_error(stack_frames(shat, 3), stack_frames(gt, 3))
    assert error.dtype == dtype and error.shape == ()
    assert round(float(error), 4) == PTA_E3D[name]


def test_matches_scipy_reference_on_a_benchmark_sequence(shared_data):
    data = scipy.io.loadmat(shared_data / "nrsfm" / "dance.mat")
    shat = data["Shat"] / float(data["scale"].squeeze())
    gt = data["S"]
    error = nrsfm_error(
        stack_frames(torch.from_numpy(shat), 3), stack_frames(torch.from_numpy(gt), 3)
    )
    np.testing.assert_allclose(float(error), e3d_reference(shat, gt), rtol=1e-12)


# ----------------------------------------------------------------------------------------------
# hand-made cases
# ----------------------------------------------------------------------------------------------


def test_copy_shifted_per_frame_gives_zero(dtype):
    y = sequence(dtype=dtype)
    shift = torch.randn(y.shape[0], 1, 3, generator=torch.Generator().manual_seed(1)).to(dtype)
    assert_zero(nrsfm_error(y + shift, y), dtype)


def test_rotated_copy_gives_zero(dtype):
    y = sequence(dtype=dtype)
    r = random_rotations(1, generator=torch.Generator().manual_seed(2), dtype=dtype)[0]
    assert_zero(nrsfm_error(y @ r.T + 3.0, y), dtype)


def test_reflected_copy_gives_zero(dtype):
    """A monocular reconstruction is determined up to a reflection, which the protocol allows."""
    y = sequence(dtype=dtype)
    r = random_rotations(1, generator=torch.Generator().manual_seed(3), dtype=dtype)[0]
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=dtype))
    assert_zero(nrsfm_error(y @ (mirror @ r).T, y), dtype)
    assert_zero(nrsfm_error(-y, y), dtype)


def test_scaling_both_changes_nothing(dtype):
    x, y = sequence(dtype=dtype, seed=4), sequence(dtype=dtype, seed=5)
    torch.testing.assert_close(nrsfm_error(7.5 * x, 7.5 * y), nrsfm_error(x, y))
    assert float(nrsfm_error(x, y)) > 0.1


def test_scaled_reconstruction_is_penalised():
    """No scale is fitted: twice the ground truth is off by the mean centred radius over s."""
    y = sequence()
    yc = y - y.mean(dim=1, keepdim=True)
    s = yc.square().mean(dim=1).sqrt().mean()
    expected = yc.norm(dim=-1).mean() / s
    torch.testing.assert_close(nrsfm_error(2.0 * y, y), expected, rtol=1e-12, atol=1e-12)


def test_rotation_is_global_not_per_frame():
    """A different rotation per frame is an error (only one orthogonal matrix is fitted)."""
    y = sequence(frames=4)
    r = random_rotations(4, generator=torch.Generator().manual_seed(6), dtype=F64)
    x = torch.einsum("fij,fpj->fpi", r, y)
    assert float(nrsfm_error(x, y)) > 0.1
    assert float(nrsfm_error(x[:1], y[:1])) < 1e-12  # one frame: one rotation suffices


def test_one_point_per_frame_is_finite():
    """No spread in the ground truth (s = 0): s is taken as 1, never divided by zero."""
    y = torch.randn(5, 1, 3, dtype=F64)
    x = torch.randn(5, 1, 3, dtype=F64)
    assert float(nrsfm_error(x, y)) == 0.0  # both are their own centroids
    flat = torch.zeros(3, 4, 3, dtype=F64)
    x = sequence(frames=3, points=4)
    xc = x - x.mean(dim=1, keepdim=True)
    torch.testing.assert_close(nrsfm_error(x, flat), xc.norm(dim=-1).mean())


@pytest.mark.parametrize("seed", range(4))
def test_matches_scipy_reference_on_random_data(seed, dtype):
    x, y = sequence(dtype=dtype, seed=2 * seed), sequence(dtype=dtype, seed=2 * seed + 1)
    expected = e3d_reference(unstack_frames(x).double().numpy(), unstack_frames(y).double().numpy())
    rtol = 1e-12 if dtype == F64 else 1e-5
    np.testing.assert_allclose(float(nrsfm_error(x, y)), expected, rtol=rtol)


def test_gradient_reaches_the_reconstruction():
    x, y = sequence(seed=7).requires_grad_(), sequence(seed=8)
    (grad,) = torch.autograd.grad(nrsfm_error(x, y), x)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda a: nrsfm_error(a, y), (x,))


# ----------------------------------------------------------------------------------------------
# layout helpers
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_stack_frames_layout(dim):
    matrix = torch.randn(dim * 4, 5, dtype=F64)
    frames = stack_frames(matrix, dim)
    assert frames.shape == (4, 5, dim)
    for f in range(4):
        for k in range(dim):
            torch.testing.assert_close(frames[f, :, k], matrix[dim * f + k])
    assert torch.equal(unstack_frames(frames), matrix)


def test_stack_frames_errors():
    with pytest.raises(
        ShapeError, match=r"matrix: expected a row count that is a multiple of dim=3"
    ):
        stack_frames(torch.zeros(7, 4), 3)
    with pytest.raises(ShapeError, match=r"matrix: expected shape \(\*, \*\)"):
        stack_frames(torch.zeros(6), 3)
    with pytest.raises(ValueError, match="dim: expected a positive int, got 0"):
        stack_frames(torch.zeros(6, 4), 0)
    with pytest.raises(TypeError, match=r"matrix: expected a torch\.Tensor, got ndarray"):
        stack_frames(np.zeros((6, 4)), 3)
    with pytest.raises(ShapeError, match=r"points: expected shape \(F, P, \*\)"):
        unstack_frames(torch.zeros(6, 4))


# ----------------------------------------------------------------------------------------------
# shapes, dtypes, errors
# ----------------------------------------------------------------------------------------------


def test_dtype_and_device_preserved(dtype, device):
    x, y = sequence(dtype=dtype).to(device), sequence(dtype=dtype, seed=1).to(device)
    error = nrsfm_error(x, y)
    assert error.dtype == dtype and error.device == x.device and error.shape == ()


def test_errors():
    x = torch.zeros(4, 5, 3)
    with pytest.raises(ShapeError, match=r"shapes: expected shape \(F, P, 3\), got \(4, 5, 2\)"):
        nrsfm_error(torch.zeros(4, 5, 2), x)
    with pytest.raises(ShapeError, match=r"ground_truth: expected shape \(F, P, 3\) with F=4, P=5"):
        nrsfm_error(x, torch.zeros(3, 5, 3))
    with pytest.raises(ShapeError, match=r"shapes: expected shape \(F, P, 3\), got \(5, 3\)"):
        nrsfm_error(torch.zeros(5, 3), torch.zeros(5, 3))
    with pytest.raises(TypeError, match=r"ground_truth: expected dtype torch\.float32 like shapes"):
        nrsfm_error(x, x.double())
    with pytest.raises(TypeError, match="shapes: expected a floating-point tensor"):
        nrsfm_error(x.long(), x)
    with pytest.raises(TypeError, match=r"ground_truth: expected a torch\.Tensor, got list"):
        nrsfm_error(x, [[0.0]])
