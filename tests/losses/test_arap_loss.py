"""Tests for ttp.losses.ARAPLoss.

References: a numpy float64 twin written here with Python loops over the vertices (libigl's
``cotmatrix`` clamped at zero, each best rotation by SVD with the Kabsch reflection fix, the
energy summed edge by edge), scipy's ``Rotation.align_vectors`` for the best rotations, and
finite differences for the gradient (the rotations are constants in the backward: the envelope
theorem makes that the exact gradient of the minimised energy). Real templates: the CUB bird
(642 vertices) and Keenan Crane's Spot (2930) from the shared data.
"""

from __future__ import annotations

import igl
import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from loss_builders import icosphere_mesh, smooth_deformation, template_mesh
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck

from ttp.geometry import ShapeError, random_rotation, so3_exp
from ttp.losses import ARAPLoss


def arap_numpy(
    template: np.ndarray,
    faces: np.ndarray,
    verts: np.ndarray,
    *,
    squared: bool = True,
    normalize: bool = False,
) -> float:
    """The ARAP energy of one deformed mesh, vertex by vertex, in float64."""
    L = igl.cotmatrix(template, faces).tocsr()
    energy = 0.0
    for i in range(len(template)):
        cols = L.indices[L.indptr[i] : L.indptr[i + 1]]
        vals = L.data[L.indptr[i] : L.indptr[i + 1]]
        off = cols != i
        js, w = cols[off], np.maximum(vals[off], 0.0)
        e_t = template[i] - template[js]  # (k, 3)
        e_v = verts[i] - verts[js]
        S = (w[:, None, None] * e_t[:, :, None] * e_v[:, None, :]).sum(0)
        U, _, Wt = np.linalg.svd(S)
        R = Wt.T @ U.T
        if np.linalg.det(R) < 0:
            U[:, -1] *= -1
            R = Wt.T @ U.T
        r = e_v - e_t @ R.T
        norms = (r * r).sum(1)
        energy += float((w * (norms if squared else np.sqrt(norms))).sum())
    return energy / len(template) if normalize else energy


def as_np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


@pytest.fixture
def bird(shared_data) -> tuple[torch.Tensor, torch.Tensor]:
    return template_mesh("bird", shared_data)


@pytest.fixture
def small_mesh() -> tuple[torch.Tensor, torch.Tensor]:
    return icosphere_mesh(1)


# ---------------------------------------------------------------------------------------------
# values


@pytest.mark.parametrize("name", ["bird", "spot"])
def test_matches_numpy_reference_on_real_templates(name, shared_data, generator):
    T, F = template_mesh(name, shared_data)
    arap = ARAPLoss(T, F)
    V = smooth_deformation(T, 2, generator=generator)
    energies = arap(V, reduction="none")
    assert energies.shape == (2,) and energies.dtype == torch.float64
    for b in range(2):
        ref = arap_numpy(T.numpy(), F.numpy(), V[b].numpy())
        assert abs(float(energies[b]) - ref) <= 1e-6 * ref, (float(energies[b]), ref)
        assert ref > 1e-3  # a real deformation


@pytest.mark.parametrize(("squared", "normalize"), [(False, True), (False, False), (True, True)])
def test_variants_match_numpy_reference(squared, normalize, bird, generator):
    T, F = bird
    V = smooth_deformation(T, 1, generator=generator)
    energy = ARAPLoss(T, F, squared=squared, normalize=normalize)(V)
    ref = arap_numpy(T.numpy(), F.numpy(), V[0].numpy(), squared=squared, normalize=normalize)
    assert abs(float(energy) - ref) <= 1e-6 * ref


def test_bird_weights_are_clamped(bird):
    """13% of the bird's cotangent weights are negative; they are dropped (w = max(0, L))."""
    T, F = bird
    L = igl.cotmatrix(T.numpy(), F.numpy()).tocoo()
    off = L.row != L.col
    negative = (L.data[off] < 0).mean()
    assert 0.12 < negative < 0.15 and L.data[off].min() < -4
    arap = ARAPLoss(T, F)
    assert torch.all(arap.weights > 0)
    assert arap.edge_index.shape == (2, int((L.data[off] > 0).sum()))


def test_best_rotations_match_scipy(bird, generator):
    T, F = bird
    arap = ARAPLoss(T, F)
    V = smooth_deformation(T, 1, generator=generator)
    R = arap.best_rotations(V)[0]
    assert R.shape == (642, 3, 3) and not R.requires_grad
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(642, dtype=torch.float64))
    i, j = arap.edge_index
    for vertex in (0, 100, 321, 641):
        sel = i == vertex
        e_t = (T[vertex] - T[j[sel]]).numpy()
        e_v = (V[0, vertex] - V[0, j[sel]]).numpy()
        ref, _ = Rotation.align_vectors(e_v, e_t, weights=arap.weights[sel].numpy())
        np.testing.assert_allclose(R[vertex].numpy(), ref.as_matrix(), atol=1e-9)


def test_zero_for_rigid_motions(dtype, bird, generator):
    T, F = bird
    arap = ARAPLoss(T.to(dtype), F)
    R = random_rotation(3, generator=generator, dtype=torch.float64)
    t = torch.randn(3, 1, 3, generator=generator, dtype=torch.float64)
    V = (T @ R.transpose(-1, -2) + t).to(dtype)
    energies = arap(V, reduction="none")
    scale = float((arap.weights * arap.template_edges.pow(2).sum(-1)).sum())
    eps = torch.finfo(dtype).eps
    assert torch.all(energies.abs() < 100 * eps * scale), energies / scale


_SMALL = icosphere_mesh(1)
_SMALL_ARAP = ARAPLoss(*_SMALL)
_SMALL_V = smooth_deformation(_SMALL[0], 1, generator=torch.Generator().manual_seed(0))
_FLOATS = st.floats(-3.0, 3.0, allow_nan=False)


@given(axis_angle=st.tuples(_FLOATS, _FLOATS, _FLOATS), shift=st.tuples(_FLOATS, _FLOATS, _FLOATS))
def test_invariant_to_rigid_motions_of_the_deformed_mesh(axis_angle, shift):
    """E(V Q^T + t) = E(V): the local rotations absorb any rotation of the deformed mesh."""
    Q = so3_exp(torch.tensor(axis_angle, dtype=torch.float64))
    moved = _SMALL_V @ Q.T + torch.tensor(shift, dtype=torch.float64)
    torch.testing.assert_close(_SMALL_ARAP(moved), _SMALL_ARAP(_SMALL_V), rtol=1e-10, atol=0)


def test_non_negative_under_large_deformations(bird, generator):
    T, F = bird
    V = T + 0.5 * torch.randn(4, *T.shape, generator=generator, dtype=torch.float64)
    assert torch.all(ARAPLoss(T, F)(V, reduction="none") >= 0)


def test_batch_size_can_change_between_calls(small_mesh, generator):
    T, F = small_mesh
    arap = ARAPLoss(T, F)
    V = smooth_deformation(T, 5, generator=generator)
    singles = torch.stack([arap(V[b : b + 1]) for b in range(5)])
    for batch in (3, 1, 5, 2):
        torch.testing.assert_close(arap(V[:batch], reduction="none"), singles[:batch])
    torch.testing.assert_close(arap(V), singles.mean())
    torch.testing.assert_close(arap(V, reduction="sum"), singles.sum())


def test_dtype_follows_the_input(small_mesh, generator):
    T, F = small_mesh
    arap = ARAPLoss(T, F)  # float64 buffers
    V = smooth_deformation(T, 2, generator=generator)
    e32 = arap(V.float(), reduction="none")
    assert e32.dtype == torch.float32
    torch.testing.assert_close(e32.double(), arap(V, reduction="none"), rtol=1e-4, atol=0)
    assert ARAPLoss(T.float(), F).weights.dtype == torch.float32


# ---------------------------------------------------------------------------------------------
# gradients


def test_gradcheck_small_mesh(small_mesh, generator):
    T, F = small_mesh
    arap = ARAPLoss(T, F)
    V = smooth_deformation(T, 2, generator=generator).requires_grad_()
    assert gradcheck(lambda x: arap(x, reduction="none"), (V,))


def test_gradcheck_unsquared_variant(small_mesh, generator):
    """With rotations held constant the unsquared variant's gradient is its partial derivative
    at those rotations; gradcheck checks it with the rotations fixed."""
    T, F = small_mesh
    arap = ARAPLoss(T, F, squared=False, normalize=True)
    V = smooth_deformation(T, 1, generator=generator)
    R = arap.best_rotations(V)
    i, j = arap.edge_index

    def fixed_rotation_energy(x: torch.Tensor) -> torch.Tensor:
        r = (x[:, i] - x[:, j]) - torch.einsum("beij,ej->bei", R[:, i], arap.template_edges)
        return (arap.weights * r.pow(2).sum(-1).sqrt()).sum(-1) / T.shape[0]

    V.requires_grad_()
    (grad,) = torch.autograd.grad(arap(V), V)
    (ref,) = torch.autograd.grad(fixed_rotation_energy(V).sum(), V)
    torch.testing.assert_close(grad, ref)


def test_gradient_matches_finite_differences_on_the_bird(bird, generator):
    """Central differences of the full energy (rotations re-solved at every evaluation)."""
    T, F = bird
    arap = ARAPLoss(T, F)
    V = smooth_deformation(T, 1, generator=generator).requires_grad_()
    (grad,) = torch.autograd.grad(arap(V), V)
    for _ in range(3):
        d = torch.randn(V.shape, generator=generator, dtype=torch.float64)
        h = 1e-5
        with torch.no_grad():
            fd = (arap(V + h * d) - arap(V - h * d)) / (2 * h)
        analytic = (grad * d).sum()
        assert abs(float(fd - analytic)) <= 1e-6 * abs(float(analytic)), (fd, analytic)


@pytest.mark.parametrize("perturbation", [0.0, 1e-8, 1e-4])
def test_gradient_finite_at_degenerate_rotations(perturbation, generator):
    """A regular icosphere, undeformed: each one-ring is symmetric, S_i has repeated singular
    values, and the SVD backward would divide by zero. The gradient is finite and right."""
    T, F = icosphere_mesh(1, stretch=(1.0, 1.0, 1.0))
    arap = ARAPLoss(T, F)
    V = T[None] + perturbation * torch.randn(1, *T.shape, generator=generator, dtype=T.dtype)
    V.requires_grad_()
    energy = arap(V)
    (grad,) = torch.autograd.grad(energy, V)
    assert torch.all(torch.isfinite(grad))
    if perturbation == 0:
        assert energy.abs() < 1e-28 and grad.abs().max() < 1e-13
    assert gradcheck(lambda x: arap(x, reduction="none"), (V.detach().requires_grad_(),))


def test_gradient_flows_to_a_leaf_basis(small_mesh, generator):
    T, F = small_mesh
    arap = ARAPLoss(T, F)
    basis = (0.1 * torch.randn(3, *T.shape, generator=generator, dtype=T.dtype)).requires_grad_()
    energies = arap.basis_loss(basis, reduction="none")
    assert energies.shape == (3,)
    torch.testing.assert_close(energies, arap(T + basis, reduction="none"))
    energies.sum().backward()
    assert torch.all(torch.isfinite(basis.grad)) and basis.grad.abs().sum() > 0
    one = basis[:1].detach().requires_grad_()
    assert gradcheck(lambda b: arap.basis_loss(b, reduction="none"), (one,))


# ---------------------------------------------------------------------------------------------
# errors, module


def test_errors(small_mesh):
    T, F = small_mesh
    with pytest.raises(ShapeError, match=r"template_verts: expected shape \(N, 3\)"):
        ARAPLoss(T[None], F)
    with pytest.raises(TypeError, match="faces: expected an integer tensor"):
        ARAPLoss(T, F.double())
    with pytest.raises(ValueError, match=r"faces: indices must lie in \[0, 42\)"):
        ARAPLoss(T, F + 1)
    flat = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="faces: a degenerate face"):
        ARAPLoss(flat, torch.tensor([[0, 1, 2], [0, 3, 1]]))
    arap = ARAPLoss(T, F)
    with pytest.raises(ShapeError, match=r"verts: expected shape \(B, 42, 3\)"):
        arap(T)
    with pytest.raises(ShapeError, match=r"basis: expected shape \(K, 42, 3\)"):
        arap.basis_loss(T[None, :40])
    with pytest.raises(ValueError, match="reduction: expected one of"):
        arap(T[None], reduction="avg")


def test_module_has_no_parameters_and_moves_with_to(small_mesh):
    T, F = small_mesh
    arap = ARAPLoss(T, F)
    assert list(arap.parameters()) == []
    assert {name for name, _ in arap.named_buffers()} == {
        "template", "edge_index", "weights", "template_edges"
    }  # fmt: skip
    assert arap.to(torch.float32).weights.dtype == torch.float32
    assert "num_verts=42" in repr(arap)
