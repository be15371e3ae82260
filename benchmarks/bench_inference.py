r"""Single-image TTP inference on the CPU: the figure a reader of the paper compares first.

The model is :class:`ttp.models.TTP` as the paper builds it: a ResNet-18 encoder
(:class:`~ttp.models.ResNet18Encoder`, width 64, 256 x 4 x 4 output), the linear head, K = 16
modes on the 642-vertex bird (:func:`ttp.data.bird_template`, no shared data needed) and the
paper's solve, four rounds of the alternation (the model's default solver); eval mode, no
gradients, float32, a 256 x 256 image. The paper reports 0.149 s per image on an RTX 2080 Ti
with four rounds (0.071 s with one).

Groups ``ttp inference B=<B> threads=<T>`` (B in {1, 32}, T in {1, 2}) hold:

- ``model``: ``model(images)`` end to end, mesh out (``.vertices``);
- ``encoder``, ``head``, ``solve``: the three parts on the same inputs (the solve on the
  head's points), so their medians show where the time goes;
- ``model for_inference`` and ``model for_inference bfloat16``: the same model's
  :meth:`~ttp.models.TTP.for_inference` copies (batch norms folded, channels-last; the
  second with bfloat16 convolutions), end to end; ``extra_info["max_point_difference"]`` is
  their largest regressed-point difference to the model's, in NDC.

``extra_info`` of ``encoder``: ``gflops`` (multiply-adds x 2 of its convolutions and linear
layers, counted by forward hooks), ``matmul_gflops_per_s`` (a 1024 x 1024 float32 matmul
measured on the same threads just before) and ``floor_ms`` (their ratio: the encoder's time
if it ran at matmul speed).

``TTP_BENCH_SMOKE=1``: width 8, 64 px, B = 1, one thread.
"""

from __future__ import annotations

import os
import time

import pytest
import torch
from torch import nn

from ttp.data import bird_template
from ttp.models import TTP, ResNet18Encoder

SMOKE = os.environ.get("TTP_BENCH_SMOKE", "0") not in ("", "0")
SIZE = 64 if SMOKE else 256
WIDTH = 8 if SMOKE else 64
BATCHES = (1,) if SMOKE else (1, 32)
THREADS = (1,) if SMOKE else (1, 2)


@pytest.fixture(scope="module")
def model() -> TTP:
    torch.manual_seed(0)
    bird = bird_template(3)
    ttp = TTP(bird.verts, bird.faces, num_basis=16, encoder=ResNet18Encoder(width=WIDTH))
    return ttp.eval()


def _images(batch: int) -> torch.Tensor:
    return torch.rand(batch, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(batch))


def _flops(module: nn.Module, images: torch.Tensor) -> float:
    """2 x the multiply-adds of the convolutions and linear layers of one forward."""
    total = [0.0]

    def conv(m: nn.Conv2d, _inputs, output: torch.Tensor) -> None:
        k = m.kernel_size[0] * m.kernel_size[1] * m.in_channels // m.groups
        total[0] += 2.0 * k * output.numel()

    def linear(m: nn.Linear, _inputs, output: torch.Tensor) -> None:
        total[0] += 2.0 * m.in_features * output.numel()

    hooks = [
        m.register_forward_hook(conv if isinstance(m, nn.Conv2d) else linear)
        for m in module.modules()
        if isinstance(m, (nn.Conv2d, nn.Linear))
    ]
    with torch.no_grad():
        module(images)
    for h in hooks:
        h.remove()
    return total[0]


def _matmul_gflops_per_s() -> float:
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a @ b
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * 1024**3 / best / 1e9


@pytest.fixture
def threads(request):
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


@pytest.mark.parametrize("threads", THREADS, indirect=True, ids=lambda t: f"threads={t}")
@pytest.mark.parametrize("batch", BATCHES, ids=lambda b: f"B={b}")
@pytest.mark.parametrize(
    "part",
    ["model", "encoder", "head", "solve", "model for_inference", "model for_inference bfloat16"],
)
def test_inference(benchmark, model, batch, threads, part):
    benchmark.group = f"ttp inference B={batch} threads={threads}"
    benchmark.name = part
    images = _images(batch)
    with torch.no_grad():
        features = model.encoder(images).flatten(1)
        points, visibility = model.regress(images)
    copies = {
        "model for_inference": lambda: model.for_inference(),
        "model for_inference bfloat16": lambda: model.for_inference(bfloat16=True),
    }
    fast = copies[part]() if part in copies else None
    calls = {
        "model": lambda: model(images).vertices,
        "model for_inference": lambda: fast(images).vertices,
        "model for_inference bfloat16": lambda: fast(images).vertices,
        "encoder": lambda: model.encoder(images),
        "head": lambda: model.head(features),
        "solve": lambda: model.solver(points, model.template, model.basis, visibility).vertices,
    }
    if part == "encoder":
        gflops = _flops(model.encoder, images) / 1e9
        rate = _matmul_gflops_per_s()
        benchmark.extra_info.update(
            gflops=round(gflops, 3),
            matmul_gflops_per_s=round(rate, 1),
            floor_ms=round(1e3 * gflops / rate, 2),
        )
    if fast is not None:
        with torch.no_grad():
            difference = (fast.regress(images)[0] - points).abs().max()
        benchmark.extra_info["max_point_difference"] = float(difference)
    with torch.no_grad():
        out = benchmark(calls[part])
    assert torch.isfinite(out).all()
