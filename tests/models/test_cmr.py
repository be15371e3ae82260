"""Tests for ``ttp.models.cmr`` (the CMR regression baseline).

References: the camera and vertices recomputed from the heads' outputs; the canonical view
of ``ttp.models.reconstruction`` for the initial camera.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from model_builders import tiny_mesh, tiny_model

from ttp.geometry import ShapeError, quaternion_to_matrix
from ttp.models.cmr import CMRBaseline
from ttp.models.encoder import ResNet18Encoder
from ttp.models.reconstruction import Reconstruction, canonical_view


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return torch.rand(3, 3, 16, 16, generator=torch.Generator().manual_seed(2))


def test_output_like_ttp(images: torch.Tensor) -> None:
    model = tiny_model("cmr")
    out = model(images)
    assert isinstance(out, Reconstruction)
    assert out.points2d.shape == (3, 42, 2) and out.visibility is None
    assert out.coefficients.shape == (3, 0)
    assert out.vertices.shape == (3, 42, 3)
    assert out.converged.all() and out.converged.dtype == torch.bool
    torch.testing.assert_close(out.points2d, out.projected)
    torch.testing.assert_close(out.projected, out.camera.project(out.vertices))
    assert model.num_basis == 0 and not model.regresses_points


def test_heads_define_the_camera_and_shape(images: torch.Tensor) -> None:
    model = tiny_model("cmr")
    out = model(images)
    h = model.features(model.encoder(images).flatten(1))
    torch.testing.assert_close(out.camera.scale, 0.4 * torch.exp(model.scale_head(h)[:, 0]))
    torch.testing.assert_close(out.camera.translation, model.translation_head(h))
    q = F.normalize(model.quaternion_head(h), dim=-1)
    torch.testing.assert_close(out.camera.rotation, quaternion_to_matrix(q))
    delta = model.deformation_head(h).view(3, 42, 3)
    torch.testing.assert_close(out.vertices, model.template + delta)


def test_initial_camera_is_the_canonical_view(images: torch.Tensor) -> None:
    out = tiny_model("cmr")(images)
    expected = canonical_view().expand(3, 3, 3)
    assert (out.camera.rotation - expected).abs().max() < 0.05
    assert (out.camera.scale - 0.4).abs().max() < 0.05
    assert out.camera.translation.abs().max() < 0.05


def test_rigid_mode(images: torch.Tensor) -> None:
    model = tiny_model("cmr")
    out = model(images, deform=False)
    torch.testing.assert_close(out.vertices, model.template.expand(3, 42, 3))
    out.projected.sum().backward()
    assert model.deformation_head.weight.grad is None
    assert model.quaternion_head.weight.grad is not None


def test_gradients_and_image_points(images: torch.Tensor) -> None:
    model = tiny_model("cmr")
    torch.testing.assert_close(model.image_points(images), model(images).projected)
    model(images, render=True).renders.silhouette.sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_float64(images: torch.Tensor) -> None:
    model = tiny_model("cmr", dtype=torch.float64)
    out = model(images.double())
    assert out.vertices.dtype == torch.float64 and out.camera.rotation.dtype == torch.float64


def test_errors() -> None:
    verts, faces = tiny_mesh()
    encoder = ResNet18Encoder(out_channels=8, width=4, output_size=1)
    with pytest.raises(ValueError, match="hidden"):
        CMRBaseline(verts, faces, encoder=encoder, hidden=0)
    with pytest.raises(ValueError, match="init_scale"):
        CMRBaseline(verts, faces, encoder=encoder, init_scale=-1.0)
    with pytest.raises(ShapeError, match="template"):
        CMRBaseline(verts[None], faces, encoder=encoder)
    model = CMRBaseline(verts, faces, encoder=encoder, hidden=8)
    with pytest.raises(ShapeError, match="image"):
        model(torch.rand(3, 16, 16))


def test_for_inference(images: torch.Tensor) -> None:
    model = tiny_model("cmr").eval()
    fast, fast_bf16 = model.for_inference(), model.for_inference(bfloat16=True)
    with torch.no_grad():
        expected, got, got_bf16 = model(images), fast(images), fast_bf16(images)
    assert type(fast) is CMRBaseline and not fast.training
    assert not any(p.requires_grad for p in fast.parameters())
    torch.testing.assert_close(got.vertices, expected.vertices, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got.camera.rotation, expected.camera.rotation, rtol=1e-4, atol=1e-5)
    assert got_bf16.vertices.dtype == torch.float32
    torch.testing.assert_close(got_bf16.vertices, expected.vertices, rtol=0.05, atol=0.05)
