"""Tests for ttp.losses.shape (deformation L2) and ttp.losses.texture (masked L1, masked SSIM,
perceptual).

References: numpy formulas written out here; ``kornia.losses.ssim_loss`` and
``kornia.metrics.ssim`` for SSIM; an LPIPS-style distance written out layer by layer for the
perceptual loss with a tiny random conv net; finite differences.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from kornia.losses import ssim_loss
from kornia.metrics import ssim
from loss_builders import ellipse_masks, tiny_feature_network
from torch.autograd import gradcheck

from ttp.geometry import ShapeError
from ttp.losses import deformation_loss, perceptual_loss, texture_l1_loss, texture_ssim_loss


def as_np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


def rand(*shape: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    return torch.rand(*shape, generator=generator, dtype=torch.float64).to(dtype)


# ---------------------------------------------------------------------------------------------
# deformation_loss


def test_deformation_matches_numpy(dtype, device, generator):
    T = torch.randn(9, 3, generator=generator, dtype=torch.float64).to(device=device, dtype=dtype)
    V = T + 0.1 * torch.randn(2, 9, 3, generator=generator, dtype=torch.float64).to(device, dtype)
    values = deformation_loss(V, T, reduction="none")
    assert values.shape == (2,) and values.dtype == dtype and values.device == device
    ref = ((as_np(V) - as_np(T)) ** 2).sum(-1).mean(-1)
    np.testing.assert_allclose(as_np(values), ref, rtol=1e-5 if dtype == torch.float32 else 1e-12)
    torch.testing.assert_close(deformation_loss(V, T.expand(2, 9, 3), reduction="none"), values)
    assert deformation_loss(T[None], T) == 0


def test_deformation_gradcheck(generator):
    T = torch.randn(5, 3, generator=generator, dtype=torch.float64).requires_grad_()
    V = torch.randn(2, 5, 3, generator=generator, dtype=torch.float64).requires_grad_()
    assert gradcheck(lambda v, t: deformation_loss(v, t, reduction="none"), (V, T))


def test_deformation_errors():
    with pytest.raises(ShapeError, match=r"template: expected shape \(N, 3\) with N=5"):
        deformation_loss(torch.zeros(2, 5, 3), torch.zeros(4, 3))
    with pytest.raises(ShapeError, match=r"template: expected shape \(B, N, 3\) with B=2, N=5"):
        deformation_loss(torch.zeros(2, 5, 3), torch.zeros(3, 5, 3))
    with pytest.raises(TypeError, match=r"template: expected a floating-point tensor"):
        deformation_loss(torch.zeros(2, 5, 3), torch.zeros(5, 3, dtype=torch.int64))


# ---------------------------------------------------------------------------------------------
# texture_l1_loss


def test_texture_l1_matches_numpy(dtype, device, generator):
    r = rand(3, 3, 8, 6, generator=generator, dtype=dtype).to(device)
    x = rand(3, 3, 8, 6, generator=generator, dtype=dtype).to(device)
    m = ellipse_masks(3, 8, 6, generator=generator, dtype=dtype).to(device)
    m[0] *= 0.5  # soft weights
    values = texture_l1_loss(r, x, m, reduction="none")
    assert values.shape == (3,) and values.dtype == dtype and values.device == device
    d = np.abs(as_np(r) - as_np(x)).mean(1)
    ref = (as_np(m) * d).sum((1, 2)) / as_np(m).sum((1, 2))
    np.testing.assert_allclose(as_np(values), ref, rtol=1e-5 if dtype == torch.float32 else 1e-12)


def test_texture_l1_ignores_the_background(generator):
    r = rand(1, 3, 6, 6, generator=generator)
    m = torch.zeros(1, 6, 6, dtype=torch.float64)
    m[0, 2:4, 2:4] = 1.0
    x = r.clone()
    x[..., 0, :] = 5.0  # background only
    assert texture_l1_loss(r, x, m) == 0


def test_texture_l1_empty_mask_and_gradcheck(generator):
    r = rand(2, 3, 4, 4, generator=generator).requires_grad_()
    x = rand(2, 3, 4, 4, generator=generator)
    loss = texture_l1_loss(r, x, torch.zeros(2, 4, 4, dtype=torch.float64))
    loss.backward()
    assert loss == 0 and torch.all(r.grad == 0)
    m = ellipse_masks(2, 4, 4, generator=generator) + 0.1
    assert gradcheck(
        lambda a: texture_l1_loss(a, x, m, reduction="none"), (r.detach().requires_grad_(),)
    )


# ---------------------------------------------------------------------------------------------
# texture_ssim_loss


def test_ssim_full_mask_is_kornias_ssim_loss(dtype, generator):
    r = rand(2, 3, 16, 16, generator=generator, dtype=dtype)
    x = (r + 0.1 * rand(2, 3, 16, 16, generator=generator, dtype=dtype)).clamp(0, 1)
    ones = torch.ones(2, 16, 16, dtype=dtype)
    values = texture_ssim_loss(r, x, ones, reduction="none")
    assert values.shape == (2,) and values.dtype == dtype
    for b in range(2):
        torch.testing.assert_close(values[b], ssim_loss(r[b : b + 1], x[b : b + 1], 11))


def test_ssim_masked_average(generator):
    r = rand(2, 3, 12, 12, generator=generator)
    x = rand(2, 3, 12, 12, generator=generator)
    m = ellipse_masks(2, 12, 12, generator=generator)
    values = texture_ssim_loss(r, x, m, window_size=5, reduction="none")
    sim = ssim(r * m[:, None], x * m[:, None], 5)
    d = (0.5 * (1 - sim)).mean(1)
    ref = (d * m).sum((1, 2)) / m.sum((1, 2))
    torch.testing.assert_close(values, ref)
    assert torch.all((values >= 0) & (values <= 1))


def test_ssim_identical_zero_empty_zero_and_gradient(generator):
    r = rand(2, 3, 12, 12, generator=generator).requires_grad_()
    m = ellipse_masks(2, 12, 12, generator=generator)
    assert texture_ssim_loss(r, r, m) < 1e-6
    x = rand(2, 3, 12, 12, generator=generator)
    loss = texture_ssim_loss(r, x, torch.zeros(2, 12, 12, dtype=torch.float64))
    loss.backward()
    assert loss == 0 and torch.all(r.grad == 0)
    small = rand(1, 1, 6, 6, generator=generator).requires_grad_()
    target = rand(1, 1, 6, 6, generator=generator)
    ms = torch.ones(1, 6, 6, dtype=torch.float64)
    assert gradcheck(lambda a: texture_ssim_loss(a, target, ms, window_size=3), (small,))


def test_ssim_errors():
    r, m = torch.zeros(1, 3, 8, 8), torch.ones(1, 8, 8)
    with pytest.raises(ValueError, match="window_size: expected a positive odd int"):
        texture_ssim_loss(r, r, m, window_size=4)
    with pytest.raises(ShapeError, match=r"image: expected shape \(B, C, H, W\) with B=1, C=3"):
        texture_ssim_loss(r, torch.zeros(1, 1, 8, 8), m)
    with pytest.raises(ShapeError, match=r"mask: expected shape \(B, H, W\) with B=1, H=8, W=8"):
        texture_ssim_loss(r, r, torch.ones(1, 8, 7))


# ---------------------------------------------------------------------------------------------
# perceptual_loss


def lpips_reference(render, image, network, weights=None) -> torch.Tensor:
    """(B,) LPIPS-style distance, each image through the network on its own."""
    out = []
    for b in range(render.shape[0]):
        fr = network(render[b : b + 1])
        fx = network(image[b : b + 1])
        total = 0.0
        for layer, (a, c) in enumerate(zip(fr, fx, strict=True)):
            a = a / a.norm(dim=1, keepdim=True)
            c = c / c.norm(dim=1, keepdim=True)
            d = (a - c) ** 2
            if weights is not None:
                d = d * weights[layer][None, :, None, None]
            total = total + d.sum(1).mean()
        out.append(total)
    return torch.stack(out)


def test_perceptual_matches_reference(dtype, generator):
    net = tiny_feature_network(generator=generator, dtype=dtype)
    r = rand(3, 3, 8, 8, generator=generator, dtype=dtype)
    x = rand(3, 3, 8, 8, generator=generator, dtype=dtype)
    with torch.no_grad():
        values = perceptual_loss(r, x, net, reduction="none")
        ref = lpips_reference(r, x, net)
        w = [rand(8, generator=generator, dtype=dtype), rand(16, generator=generator, dtype=dtype)]
        weighted = perceptual_loss(r, x, net, weights=w, reduction="none")
        ref_weighted = lpips_reference(r, x, net, w)
    assert values.shape == (3,) and values.dtype == dtype
    tol = {"rtol": 1e-4, "atol": 1e-6} if dtype == torch.float32 else {}
    torch.testing.assert_close(values, ref, **tol)
    torch.testing.assert_close(weighted, ref_weighted, **tol)


def test_perceptual_mask_multiplies_the_images(generator):
    net = tiny_feature_network(generator=generator)
    r = rand(2, 3, 8, 8, generator=generator)
    x = rand(2, 3, 8, 8, generator=generator)
    m = ellipse_masks(2, 8, 8, generator=generator)
    torch.testing.assert_close(
        perceptual_loss(r, x, net, mask=m), perceptual_loss(r * m[:, None], x * m[:, None], net)
    )


def test_perceptual_is_invariant_to_feature_scale(generator):
    """Channel normalisation: scaling every feature map by a constant changes nothing."""
    net = tiny_feature_network(generator=generator)
    r = rand(2, 3, 8, 8, generator=generator)
    x = rand(2, 3, 8, 8, generator=generator)
    scaled = lambda images: [7.0 * f for f in net(images)]  # noqa: E731
    torch.testing.assert_close(perceptual_loss(r, x, scaled), perceptual_loss(r, x, net))


def test_perceptual_gradcheck_and_zero_features(generator):
    net = tiny_feature_network(generator=generator)
    r = rand(1, 3, 4, 4, generator=generator).requires_grad_()
    x = rand(1, 3, 4, 4, generator=generator)
    assert gradcheck(lambda a: perceptual_loss(a, x, net), (r,))
    # zero feature vectors (black images through a bias-free network) give finite gradients
    relu = lambda images: [F.relu(images), F.avg_pool2d(images, 2)]  # noqa: E731
    black = torch.zeros(1, 3, 4, 4, dtype=torch.float64, requires_grad=True)
    loss = perceptual_loss(black, x, relu)
    loss.backward()
    assert torch.isfinite(loss) and torch.all(torch.isfinite(black.grad))


def test_perceptual_errors(generator):
    net = tiny_feature_network(generator=generator)
    r = torch.zeros(2, 3, 8, 8, dtype=torch.float64)
    with pytest.raises(TypeError, match="network: expected it to return a sequence"):
        perceptual_loss(r, r, lambda x: x)
    with pytest.raises(ShapeError, match=r"network output 0: expected shape \(4, C, \*, \*\)"):
        perceptual_loss(r, r, lambda x: [x[:2]])
    with pytest.raises(ShapeError, match="weights: expected one tensor per feature map"):
        perceptual_loss(r, r, net, weights=[torch.ones(8, dtype=torch.float64)])
    with pytest.raises(ShapeError, match=r"weights\[1\]: expected shape \(C,\) with C=16"):
        perceptual_loss(r, r, net, weights=[torch.ones(8), torch.ones(8)])
