r"""Speed and memory of the rasteriser, forward and forward + backward, against PyTorch3D.

Inputs: B = 8 copies of the template (``builders.template_mesh``: the bird, 642 vertices and
1280 faces, or an icosphere of the same size without the shared data), normalised, under random
rotations at scale 0.45 (about 12% of the image covered), projected to NDC by
``builders.projected_meshes``; float32; images 128 x 128 and 256 x 256.

Groups (``<op> S=<size> <pass>``, pass ``forward`` or ``forward+backward``):

- ``rasterize K=1`` / ``rasterize K=8``: :func:`ttp.render.rasterize`; the backward is that of
  the sum of the barycentrics and the finite depths with respect to the vertices;
- ``soft_silhouette``: :func:`ttp.render.soft_silhouette` with ``sigma = 1e-4``; the backward is
  that of the silhouette's sum.

Each group holds ``ttp`` and, when ``pytorch3d`` imports, ``pytorch3d`` on the same inputs
(``rasterize_meshes`` with ``bin_size=0``, the naive CPU path, ``faces_per_pixel`` 1 or 8; for the
soft silhouette ``blur_radius = sigma * log(1 / 1e-4 - 1)``, 8 faces per pixel and
``sigmoid_alpha_blend``'s silhouette ``1 - prod(1 - sigmoid(-d / sigma))``), so
``benchmarks/compare.py`` prints ratios from one run. PyTorch3D has no CPU wheel for this torch
and builds from source for 20 minutes or more; where it is absent, its figures measured by the
issue's author on this machine kind (B = 8, 1280 faces, 128 x 128, 2 threads, forward +
backward) are recorded in ``extra_info["pytorch3d_anchor_ms"]`` of the matching ``ttp`` entry
instead.

``extra_info["peak_memory_mb"]`` of each ``ttp`` entry: the growth of the peak resident memory
of a fresh Python process over one call (Linux ``VmHWM`` after the call, reset just before it,
minus ``VmRSS`` before it; inputs already built), for the issue's goal of a 256 x 256 soft
silhouette forward + backward under 1 GB.

``TTP_BENCH_SMOKE=1``: B = 1, 32 x 32, one round, no memory subprocess.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

# conftest.py puts tests/ on sys.path under pytest; this does it for `python bench_render.py`
_TESTS = str(Path(__file__).resolve().parents[1] / "tests")
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)

from builders import projected_meshes, template_mesh  # noqa: E402

from ttp.render import rasterize, soft_silhouette  # noqa: E402

SMOKE = os.environ.get("TTP_BENCH_SMOKE", "0") not in ("", "0")
BATCH = 1 if SMOKE else 8
SIZES = (32,) if SMOKE else (128, 256)
SIGMA = 1e-4
MIN_PROBABILITY = 1e-4

#: PyTorch3D 0.7.9 built from source on a 2-core machine of this benchmark's kind (B = 8, the
#: bird's 1280 faces, 128 x 128, 2 threads), forward + backward, in ms: hard rasterisation
#: with 1 face per pixel, and the soft silhouette with 8 faces per pixel. (Figures of
#: 1300 + 2200 and 1500 + 16000 ms recorded here earlier came from a slower machine.)
PYTORCH3D_ANCHOR_MS = {
    ("rasterize K=1", 128): {"forward+backward": 1160.0},
    ("soft_silhouette", 128): {"forward+backward": 5340.0},
}

try:
    import pytorch3d  # noqa: F401

    HAVE_PYTORCH3D = True
except ImportError:
    HAVE_PYTORCH3D = False


def make_inputs(batch: int = BATCH, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, str]:
    verts, faces, name = template_mesh()
    generator = torch.Generator().manual_seed(seed)
    return projected_meshes(verts, batch, generator=generator), faces, name


def _ttp_op(op: str, size: int) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    if op.startswith("rasterize"):
        k = int(op.split("K=")[1])

        def run(verts, faces):
            fragments = rasterize(verts, faces, size, k)
            depth = fragments.depth
            return fragments.barycentric.sum() + depth[torch.isfinite(depth)].sum()

        return run

    def run(verts, faces):
        return soft_silhouette(verts, faces, size, SIGMA, min_probability=MIN_PROBABILITY).sum()

    return run


def _pytorch3d_op(op: str, size: int) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    from pytorch3d.renderer.mesh.rasterize_meshes import rasterize_meshes
    from pytorch3d.structures import Meshes

    def meshes(verts, faces):
        # PyTorch3D's NDC has +x left and +y up; ttp's has x right and y down
        flipped = verts * verts.new_tensor([-1.0, -1.0, 1.0])
        return Meshes(verts=list(flipped), faces=[faces] * verts.shape[0])

    if op.startswith("rasterize"):
        k = int(op.split("K=")[1])

        def run(verts, faces):
            _, zbuf, bary, _ = rasterize_meshes(
                meshes(verts, faces), size, 0.0, k, bin_size=0, perspective_correct=False
            )
            return bary.sum() + zbuf[zbuf >= 0].sum()

        return run

    blur = SIGMA * math.log(1 / MIN_PROBABILITY - 1)

    def run(verts, faces):
        pix_to_face, _, _, dists = rasterize_meshes(
            meshes(verts, faces), size, blur, 8, bin_size=0, perspective_correct=False
        )
        prob = torch.sigmoid(-dists / SIGMA) * (pix_to_face >= 0)
        return (1 - torch.prod(1 - prob, dim=-1)).sum()

    return run


CASES = [
    (op, size) for size in SIZES for op in ("rasterize K=1", "rasterize K=8", "soft_silhouette")
]
IMPLS = {"ttp": _ttp_op}
if HAVE_PYTORCH3D:
    IMPLS["pytorch3d"] = _pytorch3d_op


def peak_memory_mb(op: str, size: int, backward: bool) -> float:
    """Peak resident-memory growth (MB) of one call in a fresh process, inputs prebuilt.

    Linux: the process's high-water mark is reset (``/proc/self/clear_refs``) just before the
    call and read back (``VmHWM``) after it, minus the resident size before it.
    """
    code = f"""
import sys, torch
sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
sys.path.insert(0, {str(Path(__file__).resolve().parents[1] / "tests")!r})
from bench_render import make_inputs, _ttp_op

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])

verts, faces, _ = make_inputs()
verts.requires_grad_({backward})
run = _ttp_op({op!r}, {size})
open("/proc/self/clear_refs", "w").write("5")
before = status("VmRSS:")
value = run(verts, faces)
if {backward}:
    value.backward()
print((status("VmHWM:") - before) / 1024)
"""
    env = dict(os.environ, TTP_BENCH_SMOKE="0")
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    return float(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("impl", sorted(IMPLS))
@pytest.mark.parametrize("backward", [False, True], ids=["forward", "forward+backward"])
@pytest.mark.parametrize(("op", "size"), CASES, ids=[f"{op} S={s}" for op, s in CASES])
def test_render(benchmark, impl: str, op: str, size: int, backward: bool) -> None:
    verts, faces, mesh = make_inputs()
    verts.requires_grad_(backward)
    run = IMPLS[impl](op, size)
    benchmark.group = f"{op} S={size} {'forward+backward' if backward else 'forward'}"
    benchmark.extra_info.update(
        impl=impl, mesh=mesh, batch=BATCH, faces=int(faces.shape[0]), image_size=size
    )

    def call():
        value = run(verts, faces)
        if backward:
            value.backward()
            verts.grad = None
        return value

    rounds = 1 if SMOKE else 5
    value = benchmark.pedantic(call, rounds=rounds, warmup_rounds=0 if SMOKE else 1)
    assert torch.isfinite(value)
    if impl == "ttp":
        anchor = PYTORCH3D_ANCHOR_MS.get((op, size), {}).get(benchmark.group.split()[-1])
        if anchor is not None and not HAVE_PYTORCH3D:
            benchmark.extra_info["pytorch3d_anchor_ms"] = anchor
        if not SMOKE and not benchmark.disabled:
            benchmark.extra_info["peak_memory_mb"] = peak_memory_mb(op, size, backward)


if __name__ == "__main__":  # print the memory figures alone: python bench_render.py
    print(json.dumps({f"{op} S={s}": peak_memory_mb(op, s, True) for op, s in CASES}, indent=1))
