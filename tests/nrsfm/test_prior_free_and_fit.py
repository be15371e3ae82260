"""Tests for ``ttp.nrsfm.prior_free_shapes``, ``choose_num_modes`` and ``fit``.

References: noise-free orthographic views of a low-rank deforming shape under known cameras
(the prior-free shapes must reproduce the tracks exactly and recover a shape of lower nuclear
norm than the truth's, or the truth itself); the benchmark's e3D (``ttp.metrics.nrsfm_error``)
for ``fit`` on such a sequence with entries missing.
"""

from __future__ import annotations

import math

import pytest
import torch

from ttp.geometry import ShapeError, WeakPerspectiveCamera, so3_exp
from ttp.metrics import nrsfm_error
from ttp.nrsfm import (
    DeformableShapeModel,
    choose_num_modes,
    fit,
    fit_shape_model,
    prior_free_shapes,
)

F64 = torch.float64


def _sequence(frames: int = 60, points: int = 15, modes: int = 2, seed: int = 0):
    """Tracks, shapes and cameras: a camera turning 5 degrees per frame about a tilted axis
    views a shape whose coefficients vary smoothly (as in the Akhter et al. sequences); the
    modes hold no rotation of the template (which a camera could take, so that the truth
    would be ambiguous)."""
    g = torch.Generator().manual_seed(seed)
    model = DeformableShapeModel(
        torch.randn(points, 3, generator=g, dtype=F64),
        torch.randn(modes, points, 3, generator=g, dtype=F64),
    )
    template, basis = model.normalized_template().detach(), model.normalized_basis().detach()
    t = torch.arange(frames, dtype=F64)
    phases = torch.arange(1, modes + 1, dtype=F64)
    coefficients = 0.25 * torch.sin(2 * math.pi * t[:, None] * phases / frames + phases)
    shapes = template + torch.einsum("fk,kpd->fpd", coefficients, basis)
    axis = torch.tensor([0.3, 1.0, 0.1], dtype=F64)
    rotation = so3_exp(torch.deg2rad(5.0 * t)[:, None] * axis / axis.norm())
    scale = 1.0 + 0.1 * torch.cos(t / 7)
    translation = torch.stack([torch.sin(t / 5), torch.cos(t / 9)], -1)
    camera = WeakPerspectiveCamera(rotation, translation, scale)
    return camera.project(shapes), shapes, camera


def test_prior_free_reproduces_the_tracks_and_beats_flat_depth() -> None:
    u, shapes, cam = _sequence()
    out = prior_free_shapes(u, cam.rotation, cam.scale, cam.translation)
    assert out.converged and out.shapes.shape == shapes.shape
    # camera-frame x, y are the tracks; object frame is the camera frame rotated back
    assert torch.allclose(out.shapes_camera[..., :2], u, atol=1e-7)
    centred = out.shapes_camera - out.shapes_camera.mean(1, keepdim=True)
    assert torch.allclose(out.shapes @ cam.rotation.transpose(1, 2), centred, atol=1e-10)
    # better than every point at the frame's mean depth (the benchmark's sanity floor)
    flat = prior_free_shapes(u, cam.rotation, cam.scale, cam.translation, iterations=1)
    truth = cam.scale[:, None, None] * (shapes - shapes.mean(1, keepdim=True))
    assert nrsfm_error(out.shapes, truth) < 0.25 * nrsfm_error(flat.shapes, truth)


def test_prior_free_of_a_rigid_shape_is_exact() -> None:
    u, shapes, cam = _sequence(modes=1)
    rigid = shapes[:1].expand_as(shapes)
    u = cam.project(rigid)
    out = prior_free_shapes(u, cam.rotation, cam.scale, cam.translation)
    truth = cam.scale[:, None, None] * (rigid - rigid.mean(1, keepdim=True))
    assert out.rank == 1 and float(nrsfm_error(out.shapes, truth)) < 1e-6


def test_prior_free_with_missing_entries() -> None:
    """Missing entries take their three coordinates from the low-rank estimate: with 20 %
    missing the error stays within twice the complete data's."""
    u, shapes, cam = _sequence()
    g = torch.Generator().manual_seed(1)
    visibility = (torch.rand(u.shape[:2], generator=g, dtype=F64) > 0.2).to(F64)
    garbage = torch.where(visibility[..., None] > 0, u, torch.full_like(u, float("nan")))
    truth = cam.scale[:, None, None] * (shapes - shapes.mean(1, keepdim=True))
    full = prior_free_shapes(u, cam.rotation, cam.scale, cam.translation)
    part = prior_free_shapes(garbage, cam.rotation, cam.scale, cam.translation, visibility)
    assert bool(torch.isfinite(part.shapes).all())
    seen = visibility > 0
    assert torch.allclose(part.shapes_camera[..., :2][seen], u[seen], atol=1e-7)
    assert nrsfm_error(part.shapes, truth) <= 2 * nrsfm_error(full.shapes, truth) + 1e-3


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"scale": -torch.ones(60, dtype=F64)}, ValueError, "scale"),
        ({"rotation": torch.eye(3, dtype=F64).expand(59, 3, 3)}, ShapeError, "rotation"),
        ({"translation": torch.zeros(60, 2)}, TypeError, "translation"),
        ({"rho": 1.0}, ValueError, "rho"),
        ({"iterations": 0}, ValueError, "iterations"),
        ({"tol": 0.0}, ValueError, "tol"),
    ],
)
def test_prior_free_bad_input(change, error, match) -> None:
    u, _, cam = _sequence()
    args = {"rotation": cam.rotation, "scale": cam.scale, "translation": cam.translation}
    args.update(change)
    with pytest.raises(error, match=match):
        prior_free_shapes(u, **args)


def test_choose_num_modes_counts_the_modes() -> None:
    for modes in (1, 3, 5):
        _, shapes, _ = _sequence(frames=80, points=20, modes=modes, seed=modes)
        assert choose_num_modes(shapes) == modes
    rigid = shapes[:1].expand(10, -1, -1)
    assert choose_num_modes(rigid) == 1  # at least one mode


def test_fit_recovers_a_deforming_sequence_with_missing_entries() -> None:
    """``fit`` with its defaults on a turning camera over a 2-mode shape: e3D a fifth of flat
    depth's (about 0.5) or less, and with 20 % of the entries NaN (visibility read from them)
    within 1.25x of that; K chosen on the complete tracks (the 99 % rule keeps 2 or 3 modes:
    the probe's prior-free shapes hold a little of their error in a third)."""
    u, shapes, cam = _sequence()
    truth = cam.scale[:, None, None] * (shapes - shapes.mean(1, keepdim=True))
    g = torch.Generator().manual_seed(2)
    holes = torch.rand(u.shape[:2], generator=g, dtype=F64) < 0.2
    u_missing = torch.where(holes[..., None], torch.full_like(u, float("nan")), u)
    assert fit(u, iterations=1).num_modes in (2, 3)
    complete = fit(u, 2, iterations=10)
    result = fit(u_missing, 2, iterations=10)
    assert result.num_modes == 2 and result.shapes.shape == shapes.shape
    assert result.basis.shape == (2, 15, 3) and result.coefficients.shape == (60, 2)
    assert bool(result.converged.all()) and bool(torch.isfinite(result.shapes).all())
    e_complete = float(nrsfm_error(complete.shapes, truth))
    assert e_complete < 0.15
    assert float(nrsfm_error(result.shapes, truth)) < 1.25 * e_complete
    assert len(result.history.loss) == 10 and result.seconds > 0


def test_fit_shapes_take_the_models_projections_not_the_noise() -> None:
    """With Gaussian noise on the tracks, the returned shapes' x, y are the refined model's
    projections (not the noisy points), and the shapes are closer to the truth than the
    prior-free shapes that reproduce the noisy points for the same cameras."""
    u, shapes, cam = _sequence(frames=80, points=20)
    truth = cam.scale[:, None, None] * (shapes - shapes.mean(1, keepdim=True))
    g = torch.Generator().manual_seed(3)
    extent = (u - u.mean(1, keepdim=True)).square().sum(-1).mean().sqrt()
    noisy = u + 0.05 * extent * torch.randn(u.shape, generator=g, dtype=F64)
    result = fit(noisy, 2, iterations=10)
    assert bool(result.converged.all())
    xy = result.shapes_camera[..., :2]
    assert (xy - noisy).square().mean() > 0.25 * (u - noisy).square().mean()  # not the data
    exact = prior_free_shapes(noisy, result.rotation, result.scale, result.translation)
    assert torch.allclose(exact.shapes_camera[..., :2], noisy, atol=1e-6)
    assert float(nrsfm_error(result.shapes, truth)) < 0.9 * float(nrsfm_error(exact.shapes, truth))


def test_fit_bad_input() -> None:
    u, _, _ = _sequence(frames=10)
    with pytest.raises(ValueError, match="k"):
        fit(u, k=-1)
    with pytest.raises(ShapeError, match="tracks"):
        fit(u[..., :1])
    with pytest.raises(ValueError, match="visibility"):
        fit(u, 1, visibility=torch.ones(u.shape[:2], dtype=F64) * torch.tensor(float("nan")))
    with pytest.raises(ShapeError, match="tracks: expected at least 2 frames of 4 points"):
        fit(u[:, :3])
    with pytest.raises(ShapeError, match="tracks: expected at least 2 frames"):
        fit(u[:1])
    with pytest.raises(ValueError, match=r"k: expected at most min\(F, 3P\) = 10"):
        fit(u, 11)
    with pytest.raises(TypeError, match="generator"):
        fit(u, 1, generator=0)
    for option, value in (("gamma", -1.0), ("iterations", 0), ("rank", 2)):
        with pytest.raises(ValueError, match=option):
            fit(u, 1, **{option: value})
    with pytest.raises(ValueError, match="tracks: expected finite"):
        fit(u.clone().fill_(float("inf")), 1, torch.ones(u.shape[:2], dtype=F64))
    with pytest.raises(ValueError, match="energy"):
        choose_num_modes(u.new_zeros(10, 15, 3), energy=1.5)
    with pytest.raises(ShapeError, match="shapes"):
        choose_num_modes(u)


def test_fit_takes_a_bool_or_float32_visibility() -> None:
    """A bool mask is 0/1 weights and a float32 one is cast (the library's rule for
    secondary inputs): both give the result of the float64 mask."""
    u, _, _ = _sequence(frames=20)
    ones = torch.ones(u.shape[:2], dtype=F64)
    reference = fit(u, 1, ones, iterations=2).shapes
    for mask in (ones.bool(), ones.float()):
        assert torch.equal(fit(u, 1, mask, iterations=2).shapes, reference)


def test_fit_shape_model_warm_start_reaches_the_same_fit(monkeypatch) -> None:
    """``warm_start=True`` starts each evaluation's solves from the last solution: fewer
    Levenberg-Marquardt iterations, the same loss history to solver tolerance."""
    u, _, _ = _sequence()
    iterations = {}
    for warm in (False, True):
        counted = []
        original = DeformableShapeModel.solve

        def spy(self, *args, _original=original, _counted=counted, **kwargs):
            out = _original(self, *args, **kwargs)
            _counted.append(int(out.iterations.sum()))
            return out

        monkeypatch.setattr(DeformableShapeModel, "solve", spy)
        _, history = fit_shape_model(u, num_modes=2, iterations=8, init="prior_free",
                                     rank=9, warm_start=warm)  # fmt: skip
        monkeypatch.setattr(DeformableShapeModel, "solve", original)
        iterations[warm] = (sum(counted), history.loss)
    (cold_iters, cold_loss), (warm_iters, warm_loss) = iterations[False], iterations[True]
    assert warm_iters < 0.8 * cold_iters
    torch.testing.assert_close(torch.tensor(warm_loss), torch.tensor(cold_loss), rtol=1e-6,
                               atol=1e-12)  # fmt: skip
