r"""Speed of the ARAP energy and the silhouette Chamfer terms, forward + backward.

ARAP (group ``arap B=<B>``, B in {8, 64}): ``ARAPLoss(template, faces)(V).backward()`` for B
deformed meshes of the CUB bird template (642 vertices, 1280 faces; the stretched icosphere of
``tests/losses/loss_builders.py`` with ``subdivisions=3``, also 642 vertices, when the shared
data is absent; ``extra_info["mesh"]`` says which), deformed by ``smooth_deformation`` (twist,
bend, ripples, a random rigid motion), float32. Implementations:

- ``ttp``: :class:`ttp.losses.ARAPLoss`, rotations by a batched SVD without gradients (exact by
  the envelope theorem);
- ``svd_autograd``: the same energy with the rotations differentiated through
  ``torch.linalg.svd`` (the straightforward way).

``extra_info``: ``max_rel_err_vs_float64`` (the energies against float64 ``ttp``),
``grads_finite`` (at the benchmark input), ``grads_finite_undeformed`` (at the undeformed
template) and ``grads_finite_regular_icosphere`` (at an undeformed regular icosphere, whose
symmetric one-rings give repeated singular values: ``svd_autograd`` is NaN there).

Chamfer (group ``chamfer B=8 256x256 N=642``): 642 points uniform in [-0.8, 0.8]^2 against
B = 8 random ellipse masks of 256 x 256 (``chamfer_problem``), float32:

- ``consistency``: :func:`chamfer_consistency_loss` with the distance fields precomputed;
- ``coverage``: :func:`chamfer_coverage_loss` over every mask pixel (chunks of 4096);
- ``coverage_sampled``: the same over 4096 sampled pixels per mask;
- ``consistency+coverage``: both terms, summed (the silhouette Chamfer of a training step).

Group ``distance_field B=8 256x256``: :func:`silhouette_distance_field` (OpenCV, once per
mask; no backward).

``TTP_BENCH_SMOKE=1``: B = 1, the 42-vertex icosphere, 32 x 32 masks, 42 points.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import pytest
import torch

# conftest.py puts tests/ on sys.path under pytest; this does it for `python bench_losses.py`
_TESTS = str(Path(__file__).resolve().parents[1] / "tests")
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)

from builders import shared_data_dir  # noqa: E402
from losses.loss_builders import (  # noqa: E402
    chamfer_problem,
    icosphere_mesh,
    smooth_deformation,
    template_mesh,
)

from ttp.losses import (  # noqa: E402
    ARAPLoss,
    chamfer_consistency_loss,
    chamfer_coverage_loss,
    silhouette_distance_field,
)

SMOKE = os.environ.get("TTP_BENCH_SMOKE", "0") not in ("", "0")
ARAP_BATCHES = (1,) if SMOKE else (8, 64)
CHAMFER_BATCH = 1 if SMOKE else 8
IMAGE_SIZE = 32 if SMOKE else 256
NUM_POINTS = 42 if SMOKE else 642
NUM_SAMPLES = 4096
DTYPE = torch.float32


@functools.cache
def arap_mesh() -> tuple[str, torch.Tensor, torch.Tensor]:
    """(name, verts (N, 3) float64, faces (F, 3))."""
    if SMOKE:
        return ("icosphere(1)", *icosphere_mesh(1))
    data = shared_data_dir()
    if (data / "templates" / "bird.obj").is_file():
        return ("bird", *template_mesh("bird", data))
    return ("icosphere(3)", *icosphere_mesh(3))


def svd_autograd_energy(arap: ARAPLoss, verts: torch.Tensor) -> torch.Tensor:
    """(B,) the ARAP energy with the Kabsch rotations differentiated through the SVD."""
    i, j = arap.edge_index
    edges = verts[:, i] - verts[:, j]
    weighted = arap.weights[:, None] * arap.template_edges
    outer = weighted[None, :, :, None] * edges[:, :, None, :]
    covariance = verts.new_zeros(verts.shape[0], arap.num_verts, 3, 3).index_add(1, i, outer)
    u, _, vh = torch.linalg.svd(covariance)
    v = vh.transpose(-1, -2)
    sign = torch.linalg.det(v @ u.transpose(-1, -2)).detach()
    fix = torch.stack((torch.ones_like(sign), torch.ones_like(sign), sign), -1)
    rotations = (v * fix[..., None, :]) @ u.transpose(-1, -2)
    rotated = torch.einsum("beij,ej->bei", rotations[:, i], arap.template_edges)
    residual = edges - rotated
    return (arap.weights * (residual * residual).sum(-1)).sum(-1)


ARAP_IMPLS = {
    "ttp": lambda arap, v: arap(v, reduction="none"),
    "svd_autograd": svd_autograd_energy,
}


@pytest.mark.parametrize("impl", list(ARAP_IMPLS))
@pytest.mark.parametrize("batch", ARAP_BATCHES)
def test_arap(benchmark, impl: str, batch: int) -> None:
    name, T, F = arap_mesh()
    benchmark.group = f"arap B={batch}"
    energy_fn = ARAP_IMPLS[impl]
    arap64 = ARAPLoss(T, F)
    arap = ARAPLoss(T.to(DTYPE), F)
    V64 = smooth_deformation(T, batch, generator=torch.Generator().manual_seed(0))
    V = V64.to(DTYPE).requires_grad_(True)

    def step() -> torch.Tensor:
        V.grad = None
        energies = energy_fn(arap, V)
        energies.sum().backward()
        return energies.detach()

    step()  # warm-up outside the measurement
    energies = benchmark(step)
    reference = arap64(V64, reduction="none")
    undeformed = T.to(DTYPE)[None].repeat(2, 1, 1).requires_grad_(True)
    energy_fn(arap, undeformed).sum().backward()
    # a regular icosphere, undeformed: symmetric one-rings, repeated singular values
    sphere, sphere_faces = icosphere_mesh(1 if SMOKE else 3, stretch=(1.0, 1.0, 1.0))
    regular = sphere.to(DTYPE)[None].requires_grad_(True)
    energy_fn(ARAPLoss(sphere.to(DTYPE), sphere_faces), regular).sum().backward()
    benchmark.extra_info.update(
        impl=impl,
        batch=batch,
        mesh=name,
        num_verts=T.shape[0],
        num_faces=F.shape[0],
        dtype=str(DTYPE).removeprefix("torch."),
        max_rel_err_vs_float64=float(((energies.double() - reference) / reference).abs().max()),
        grads_finite=bool(torch.isfinite(V.grad).all()),
        grads_finite_undeformed=bool(torch.isfinite(undeformed.grad).all()),
        grads_finite_regular_icosphere=bool(torch.isfinite(regular.grad).all()),
    )


@functools.cache
def chamfer_inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(points (B, N, 2), masks (B, S, S), distance fields (B, S, S)), float32."""
    g = torch.Generator().manual_seed(0)
    points, masks = chamfer_problem(CHAMFER_BATCH, IMAGE_SIZE, NUM_POINTS, generator=g, dtype=DTYPE)
    return points, masks, silhouette_distance_field(masks)


def _consistency(points, masks, field, generator):
    return chamfer_consistency_loss(points, field)


def _coverage(points, masks, field, generator):
    return chamfer_coverage_loss(points, masks)


def _coverage_sampled(points, masks, field, generator):
    return chamfer_coverage_loss(points, masks, num_samples=NUM_SAMPLES, generator=generator)


def _both(points, masks, field, generator):
    return chamfer_consistency_loss(points, field) + chamfer_coverage_loss(points, masks)


CHAMFER_IMPLS = {
    "consistency": _consistency,
    "coverage": _coverage,
    "coverage_sampled": _coverage_sampled,
    "consistency+coverage": _both,
}


@pytest.mark.parametrize("impl", list(CHAMFER_IMPLS))
def test_chamfer(benchmark, impl: str) -> None:
    points, masks, field = chamfer_inputs()
    benchmark.group = f"chamfer B={CHAMFER_BATCH} {IMAGE_SIZE}x{IMAGE_SIZE} N={NUM_POINTS}"
    fn = CHAMFER_IMPLS[impl]
    u = points.clone().requires_grad_(True)
    generator = torch.Generator().manual_seed(1)

    def step() -> torch.Tensor:
        u.grad = None
        loss = fn(u, masks, field, generator)
        loss.backward()
        return loss.detach()

    step()
    loss = benchmark(step)
    benchmark.extra_info.update(
        impl=impl,
        batch=CHAMFER_BATCH,
        image_size=IMAGE_SIZE,
        num_points=NUM_POINTS,
        mask_pixels_mean=float((masks >= 0.5).flatten(1).sum(-1).double().mean()),
        loss=float(loss),
        grads_finite=bool(torch.isfinite(u.grad).all()),
    )


def test_distance_field(benchmark) -> None:
    _, masks, _ = chamfer_inputs()
    benchmark.group = f"distance_field B={CHAMFER_BATCH} {IMAGE_SIZE}x{IMAGE_SIZE}"
    benchmark.extra_info.update(impl="ttp", batch=CHAMFER_BATCH, image_size=IMAGE_SIZE)
    benchmark(silhouette_distance_field, masks)
