"""``robust_object_frame`` and the frame of ``fit``'s outputs."""

from __future__ import annotations

import pytest
import torch

from ttp.geometry import ShapeError, WeakPerspectiveCamera, nearest_rotation, random_rotation
from ttp.nrsfm import fit, robust_object_frame

KW = {"dtype": torch.float64}


def _rotated_frames(shape: torch.Tensor, frames: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return shape @ random_rotation(frames, generator=g, **KW).mT


def _least_squares_frame(shapes: torch.Tensor, rounds: int = 30) -> torch.Tensor:
    """The reference: generalised Procrustes with unit weights, written out."""
    centred = shapes - shapes.mean(1, keepdim=True)
    mean = centred[0]
    for _ in range(rounds):
        rotation = nearest_rotation(mean.T @ centred)
        aligned = centred @ rotation.mT
        mean = aligned.mean(0)
    return aligned


def _spread(shapes: torch.Tensor, points: slice) -> float:
    """How far the chosen points of every frame are from frame 0's, their centroid removed."""
    part = shapes[:, points] - shapes[:, points].mean(1, keepdim=True)
    return float((part - part[0]).abs().max())


def test_a_rigid_sequence_is_one_shape() -> None:
    g = torch.Generator().manual_seed(0)
    shape = torch.randn(15, 3, generator=g, **KW)
    frame = robust_object_frame(_rotated_frames(shape, 12, 1))
    assert _spread(frame.shapes, slice(None)) < 1e-10
    assert frame.rounds < 30  # rigid to rounding: stops early
    assert torch.isfinite(frame.weights).all()


def test_the_frame_follows_the_points_that_stay_put() -> None:
    g = torch.Generator().manual_seed(2)
    shape = torch.randn(40, 3, generator=g, **KW)
    frames = _rotated_frames(shape, 30, 3)
    # a quarter of the points move by a shape-sized amount, differently in every frame
    frames[:, :10] += 0.8 * torch.randn(30, 10, 3, generator=g, **KW)
    frame = robust_object_frame(frames)
    assert _spread(frame.shapes, slice(10, None)) < 1e-6
    assert _spread(_least_squares_frame(frames), slice(10, None)) > 1e-2  # what it improves on
    assert frame.weights[:, :10].mean() < 0.5 < frame.weights[:, 10:].min()


def test_outputs_are_the_rotated_centred_input_and_invariant_to_each_frames_rotation() -> None:
    g = torch.Generator().manual_seed(4)
    frames = torch.randn(8, 20, 3, generator=g, **KW) * torch.tensor([1.0, 0.6, 0.3], **KW)
    frames[:, :3] += 0.5 * torch.randn(8, 3, 3, generator=g, **KW)
    frame = robust_object_frame(frames)
    centred = frames - frames.mean(1, keepdim=True)
    torch.testing.assert_close(frame.shapes, centred @ frame.rotation.mT)
    torch.testing.assert_close(torch.linalg.det(frame.rotation), torch.ones(8, **KW))
    turned = frames @ random_rotation(8, generator=g, **KW).mT
    again = robust_object_frame(turned).shapes
    # the same shapes, up to one rotation of the whole sequence
    common = nearest_rotation((again.mT @ frame.shapes).sum(0))  # again ~ shapes @ common.mT
    torch.testing.assert_close(again, frame.shapes @ common.mT, atol=1e-8, rtol=0)


def test_float32_and_bad_inputs() -> None:
    g = torch.Generator().manual_seed(5)
    frames = _rotated_frames(torch.randn(10, 3, generator=g, **KW), 6, 6).float()
    assert robust_object_frame(frames).shapes.dtype == torch.float32
    with pytest.raises(ShapeError, match="shapes"):
        robust_object_frame(frames[..., :2])
    with pytest.raises(ShapeError, match="at least 3 points"):
        robust_object_frame(frames[:, :2])
    bad = frames.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="shapes: expected finite values"):
        robust_object_frame(bad)
    with pytest.raises(ValueError, match="max_rounds"):
        robust_object_frame(frames, max_rounds=0)
    with pytest.raises(TypeError, match="shapes: expected a floating-point tensor"):
        robust_object_frame(frames.long())


def test_fit_returns_one_consistent_frame() -> None:
    g = torch.Generator().manual_seed(0)
    shapes = torch.randn(12, 3, generator=g, **KW) + 0.3 * torch.randn(
        40, 1, 1, generator=g, **KW
    ) * torch.randn(12, 3, generator=g, **KW)
    camera = WeakPerspectiveCamera(
        random_rotation(40, generator=g, **KW), torch.zeros(40, 2, **KW), torch.ones(40, **KW)
    )
    result = fit(camera.project(shapes), k=1, iterations=5)
    # shapes and rotation: the camera-frame shapes up to each frame's offset
    offset = result.shapes_camera - result.shapes @ result.rotation.mT
    torch.testing.assert_close(offset, offset.mean(1, keepdim=True).expand_as(offset))
    # the model, in its own frame, seen by rotation @ frame_rotation
    model = result.template + torch.einsum("fk,kpd->fpd", result.coefficients, result.basis)
    seen = model @ (result.rotation @ result.frame_rotation).mT
    projected = result.scale[:, None, None] * seen[..., :2] + result.translation[:, None]
    torch.testing.assert_close(projected, result.shapes_camera[..., :2])
