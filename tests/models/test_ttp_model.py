"""Tests for ``ttp.models.ttp_model`` (TTP) and ``ttp.models.reconstruction`` (its output,
renders and helpers).

References: the solver called directly on the regressed points; the initial points against
the canonical projection of the template; ``ttp.render`` for the renders.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from model_builders import tiny_mesh, tiny_model

from ttp.geometry import ShapeError, WeakPerspectiveCamera
from ttp.models.encoder import ResNet18Encoder
from ttp.models.reconstruction import (
    Reconstruction,
    Renders,
    canonical_view,
    render_reconstruction,
    silhouette_sigma,
)
from ttp.models.ttp_model import TTP
from ttp.render import soft_silhouette
from ttp.solvers import PoseDeformSolver


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return torch.rand(3, 3, 16, 16, generator=torch.Generator().manual_seed(1))


def test_output_shapes_and_types(images: torch.Tensor) -> None:
    model = tiny_model(num_basis=3)
    out = model(images)
    assert isinstance(out, Reconstruction)
    assert out.points2d.shape == (3, 42, 2) and out.u is out.points2d
    assert out.visibility.shape == (3, 42) and out.v is out.visibility
    assert isinstance(out.camera, WeakPerspectiveCamera)
    assert out.coefficients.shape == (3, 3)
    assert out.vertices.shape == (3, 42, 3)
    assert out.projected.shape == (3, 42, 2)
    assert out.converged.dtype == torch.bool and out.converged.shape == (3,)
    assert out.renders is None
    assert out.verts_ndc.shape == (3, 42, 3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.points2d = out.projected


def test_ranges(images: torch.Tensor) -> None:
    out = tiny_model()(images)
    assert out.points2d.abs().max() < 1
    assert ((out.visibility > 0) & (out.visibility < 1)).all()


def test_forward_is_the_solver_on_the_regressed_points(images: torch.Tensor) -> None:
    model = tiny_model(num_basis=2)
    points, visibility = model.regress(images)
    expected = model.solver(points, model.template, model.basis, visibility)
    out = model(images)
    torch.testing.assert_close(out.points2d, points)
    torch.testing.assert_close(out.vertices, expected.vertices)
    torch.testing.assert_close(out.coefficients, expected.coefficients)
    torch.testing.assert_close(out.camera.rotation, expected.rotation)
    torch.testing.assert_close(out.projected, out.camera.project(out.vertices))


def test_initial_points_are_the_canonical_projection(images: torch.Tensor) -> None:
    model = tiny_model()
    verts = model.template_init
    expected = 0.4 * (verts @ canonical_view().T)[:, :2]
    points, visibility = model.regress(images)
    # the head starts with a tenth of the default weights: the points vary little by image
    assert (points - expected).abs().max() < 0.1
    torch.testing.assert_close(visibility, torch.full_like(visibility, 0.5), atol=0.1, rtol=0)


def test_rigid_mode_and_rigid_model(images: torch.Tensor) -> None:
    model = tiny_model(num_basis=2)
    out = model(images, deform=False)
    assert out.coefficients.shape == (3, 2) and not out.coefficients.any()
    torch.testing.assert_close(out.vertices, model.template.expand(3, 42, 3))
    rigid = tiny_model(num_basis=0)
    assert rigid.basis is None and rigid.num_basis == 0
    out = rigid(images)
    assert out.coefficients.shape == (3, 0)
    torch.testing.assert_close(out.vertices, rigid.template.expand(3, 42, 3))


def test_gradients_reach_every_parameter(images: torch.Tensor) -> None:
    model = tiny_model(num_basis=2)
    out = model(images)
    (out.projected.square().sum() + out.vertices.square().sum()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.template.grad.abs().sum() > 0 and model.basis.grad.abs().sum() > 0
    assert model.head.weight.grad.abs().sum() > 0


def test_rigid_mode_leaves_the_basis_out_of_the_graph(images: torch.Tensor) -> None:
    model = tiny_model(num_basis=2)
    model(images, deform=False).projected.sum().backward()
    assert model.basis.grad is None


def test_solver_can_be_replaced(images: torch.Tensor) -> None:
    model = tiny_model(num_basis=2)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    model.solver = PoseDeformSolver(n_iters=1, method="alternate")
    one = model(images)
    model.solver = PoseDeformSolver(n_iters=4, method="alternate")
    four = model(images)
    assert not torch.allclose(one.coefficients, four.coefficients)
    assert model.state_dict().keys() == state.keys()  # the solver holds no state


def test_training_solver_is_the_solve_of_training_mode(images: torch.Tensor) -> None:
    """Train mode solves with ``training_solver``, eval mode with ``solver``."""
    one_round = PoseDeformSolver(n_iters=1, gamma=1e-2, method="alternate")
    model = tiny_model(num_basis=2)  # solver: four rounds of the alternation
    model.eval()
    four = model(images).coefficients
    model.training_solver = one_round
    torch.testing.assert_close(model(images).coefficients, four)
    model.train()  # batch statistics: deterministic for one batch
    trained = model(images).coefficients
    model.training_solver, model.solver = None, one_round
    torch.testing.assert_close(model(images).coefficients, trained)
    model.solver = PoseDeformSolver(n_iters=4, gamma=1e-2, method="alternate")
    assert not torch.allclose(model(images).coefficients, trained)


def test_float64_and_device(images: torch.Tensor, device: torch.device) -> None:
    model = tiny_model(dtype=torch.float64).to(device)
    out = model(images.to(device, torch.float64))
    for t in (out.points2d, out.visibility, out.vertices, out.camera.rotation):
        assert t.dtype == torch.float64 and t.device.type == device.type
    assert model.encoder.reduce[0].weight.dtype == torch.float64


def test_renders(images: torch.Tensor) -> None:
    model = tiny_model()
    out = model(images, render=True)
    r = out.renders
    assert isinstance(r, Renders)
    assert r.silhouette.shape == (3, 16, 16)
    assert r.texture.shape == (3, 3, 16, 16) and r.texture_mask.shape == (3, 16, 16)
    assert r.mirrored_texture.shape == (3, 3, 16, 16) and r.visible.shape == (3, 42)
    expected = soft_silhouette(out.verts_ndc, model.faces, 16, silhouette_sigma(16))
    torch.testing.assert_close(r.silhouette, expected)
    small = model.render(out, images, size=8, texture=False, mirrored=False)
    assert small.silhouette.shape == (3, 8, 8) and small.texture is None
    assert small.mirrored_texture is None and small.visible is None
    only = model.render(out, silhouette=False, texture=False, mirrored=False)
    assert only.silhouette is None


def test_texture_gradients_reach_the_points(images: torch.Tensor) -> None:
    model = tiny_model()
    out = model(images)
    renders = model.render(out, images)
    (renders.texture.sum() + renders.mirrored_texture.sum()).backward()
    assert model.head.weight.grad.abs().sum() > 0


def test_render_errors(images: torch.Tensor) -> None:
    model = tiny_model()
    out = model(images)
    with pytest.raises(ValueError, match="image: the textures need"):
        render_reconstruction(out, model.faces)
    with pytest.raises(TypeError, match="reconstruction: expected a Reconstruction"):
        render_reconstruction(out.vertices, model.faces)
    with pytest.raises(ShapeError, match="image"):
        render_reconstruction(out, model.faces, images[:2])
    with pytest.raises(ValueError, match="faces"):
        render_reconstruction(out, model.faces + 100, images)


def test_canonical_view_and_sigma() -> None:
    R = canonical_view(torch.float64)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64))
    assert torch.det(R) > 0
    # up (+z) points to the top of the image (-y), the front (-y) to the left half (x < 0)
    assert (R @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))[1] < 0
    assert (R @ torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))[0] < 0
    assert silhouette_sigma(64) == pytest.approx(0.4 * (2 / 64) ** 2)
    with pytest.raises(ValueError, match="image_size"):
        silhouette_sigma(0)


def test_errors() -> None:
    verts, faces = tiny_mesh()
    encoder = ResNet18Encoder(out_channels=8, width=4, output_size=1)
    with pytest.raises(ShapeError, match="template"):
        TTP(verts[:, :2], faces, encoder=encoder)
    with pytest.raises(ValueError, match="faces"):
        TTP(verts, faces + 42, encoder=encoder)
    with pytest.raises(ValueError, match="num_basis"):
        TTP(verts, faces, num_basis=-1, encoder=encoder)
    with pytest.raises(ValueError, match="init_scale"):
        TTP(verts, faces, init_scale=0.0, encoder=encoder)
    with pytest.raises(TypeError, match="encoder: expected a module with out_channels"):
        TTP(verts, faces, encoder=torch.nn.Identity())
    # checked at construction, not at the first forward
    with pytest.raises(TypeError, match=r"solver: expected a PoseDeformSolver .*got 'joint'"):
        TTP(verts, faces, encoder=encoder, solver="joint")
    with pytest.raises(TypeError, match=r"training_solver: expected a PoseDeformSolver"):
        TTP(verts, faces, encoder=encoder, training_solver=4)
    model = TTP(verts, faces, num_basis=1, encoder=encoder)
    with pytest.raises(ShapeError, match="image"):
        model(torch.rand(2, 1, 16, 16))
    with pytest.raises(TypeError, match=r"image: expected dtype torch\.float32"):
        model(torch.rand(2, 3, 16, 16, dtype=torch.float64))


def test_fixed_template_is_a_buffer() -> None:
    verts, faces = tiny_mesh()
    model = TTP(
        verts,
        faces,
        num_basis=0,
        learn_template=False,
        encoder=ResNet18Encoder(out_channels=8, width=4, output_size=1),
    )
    names = {n for n, _ in model.named_parameters()}
    assert "template" not in names and "template" in dict(model.named_buffers())


def test_soft_argmax_head_starts_at_the_linear_heads_points() -> None:
    verts, faces = tiny_mesh()
    torch.manual_seed(0)
    linear = TTP(verts, faces, num_basis=2, encoder=ResNet18Encoder(width=4))
    spatial = TTP(verts, faces, num_basis=2, encoder=ResNet18Encoder(width=4), head="soft_argmax")
    image = torch.rand(3, 3, 64, 64)
    u_lin, _ = linear.regress(image)
    u_sa, v_sa = spatial.regress(image)
    assert u_sa.shape == u_lin.shape == (3, 42, 2) and v_sa.shape == (3, 42)
    # both start near the template under the canonical view (the soft bumps shrink a little)
    assert (u_sa - u_lin).abs().max() < 0.1  # both heads add small image-dependent terms
    assert ((v_sa > 0) & (v_sa < 1)).all()
    out = spatial(image)
    (out.projected.square().sum() + out.visibility.sum()).backward()
    head = spatial.head
    grads = (head.maps.weight.grad, head.fuse[0].weight.grad, head.prior.grad)
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    assert spatial.encoder.trunk["layer2"][0].conv1.weight.grad.abs().sum() > 0


def test_soft_argmax_head_points_follow_the_heatmaps() -> None:
    from ttp.models.heads import SoftArgmaxPointHead

    head = SoftArgmaxPointHead(4, torch.zeros(2, 2), grid=8)
    with torch.no_grad():
        head.prior.zero_()
        head.prior[0, 1, 6] = 50.0  # a sharp peak at row 1, column 6
    maps = {"layer2": torch.zeros(1, 8, 8, 8), "layer4": torch.zeros(1, 32, 2, 2)}
    points, _ = head(maps)
    centres = (2 * torch.arange(8) + 1) / 8 - 1
    torch.testing.assert_close(
        points[0, 0], torch.stack((centres[6], centres[1])), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(points[0, 1], torch.zeros(2), atol=1e-6, rtol=0)  # uniform
    # larger maps are pooled to the lattice
    maps = {"layer2": torch.rand(1, 8, 16, 16), "layer4": torch.rand(1, 32, 4, 4)}
    assert head(maps)[0].shape == (1, 2, 2)
    with pytest.raises(ValueError, match="features"):
        head({"layer2": maps["layer2"]})
    with pytest.raises(ShapeError, match="start"):
        SoftArgmaxPointHead(4, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="grid"):
        SoftArgmaxPointHead(4, torch.zeros(2, 2), grid=0)
    with pytest.raises(ValueError, match="prior_width"):
        SoftArgmaxPointHead(4, torch.zeros(2, 2), prior_width=0.0)


def test_head_choice_is_checked() -> None:
    verts, faces = tiny_mesh()
    with pytest.raises(ValueError, match="head"):
        TTP(verts, faces, encoder=ResNet18Encoder(width=4), head="mlp")

    class Encoder(torch.nn.Module):
        out_channels, output_size = 8, 1

        def forward(self, image):
            return image.mean((2, 3), keepdim=True).repeat(1, 3, 1, 1)[:, :8]

    with pytest.raises(TypeError, match="ResNet18Encoder"):
        TTP(verts, faces, encoder=Encoder(), head="soft_argmax")


@pytest.mark.parametrize("head", ["linear", "soft_argmax"])
def test_for_inference_is_the_same_model(images: torch.Tensor, head: str) -> None:
    verts, faces = tiny_mesh()
    torch.manual_seed(0)
    encoder = ResNet18Encoder(out_channels=16, width=4, output_size=2)
    model = TTP(verts, faces, num_basis=2, encoder=encoder, head=head).eval()
    fast = model.for_inference()
    assert type(fast) is TTP and not fast.training
    assert not any(p.requires_grad for p in fast.parameters())
    assert all(p.requires_grad for p in model.parameters()) and fast.encoder is not model.encoder
    with torch.no_grad():
        expected, got = model(images), fast(images)
    torch.testing.assert_close(got.points2d, expected.points2d, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got.vertices, expected.vertices, rtol=1e-3, atol=1e-4)
    with pytest.raises(RuntimeError, match="inference copy"):
        fast.train()
    assert not fast.training and not fast.encoder.training  # refused before any change


def test_for_inference_needs_the_resnet_encoder(images: torch.Tensor) -> None:
    model = tiny_model()
    model.encoder = torch.nn.Sequential(torch.nn.Conv2d(3, 16, 8, 8), torch.nn.AdaptiveAvgPool2d(2))
    with pytest.raises(TypeError, match="for_inference: expected the model's encoder"):
        model.for_inference()
