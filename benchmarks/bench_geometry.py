"""Speed of the SO(3) exponential and logarithm, forward + backward, against kornia and theseus.

Each benchmark times ``fn(x).sum().backward()`` on 10^5 random inputs (10^3 with
``TTP_BENCH_SMOKE=1``) with ``x`` a leaf that requires grad, in float32 and float64. One
pytest-benchmark group per operation and dtype holds ttp and every peer, so the ratios come from
the same run (``python benchmarks/compare.py results/bench_geometry.json`` prints them).

Peers (all take batched ``(N, 3)`` / ``(N, 3, 3)`` tensors):

- ``kornia.conversions``: ``axis_angle_to_rotation_matrix`` / ``rotation_matrix_to_axis_angle``
  (the latter goes through a quaternion);
- ``kornia.So3``: ``So3.exp(v).matrix()`` / ``So3.from_matrix(R).log()`` (quaternion-backed);
- ``theseus.SO3``: ``SO3.exp_map(v).tensor`` / ``SO3(tensor=R).log_map()``, the object API as a
  user calls it (default construction);
- ``torchlie.functional``: ``SO3.exp`` / ``SO3.log``, the tensor-level functions theseus' class
  wraps (custom ``autograd.Function`` with analytic backward). Their log backward returns the
  tangent-space (Riemannian) gradient ``R skew(R^T G)``, not the Euclidean gradient of a formula
  in the matrix entries; ``extra_info["grad_normal_part"]`` shows which kind each peer returns.

Outside the timed call, each benchmark records in ``benchmark.extra_info``: whether the
gradient is finite at angle 0 and at angle pi (and at which of the tests' ``HARD_ANGLES`` it is
not), the max abs error of the values against scipy on the benchmark batch, and how the
gradient compares with ttp's.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
from builders import (
    HARD_ANGLES,
    axis_angles_at,
    random_axis_angles,
    random_rotations,
    rotations_at,
)
from kornia.geometry.conversions import (
    axis_angle_to_rotation_matrix,
    rotation_matrix_to_axis_angle,
)
from kornia.geometry.liegroup import So3
from scipy.spatial.transform import Rotation
from theseus import SO3 as TheseusSO3
from torchlie.functional import SO3 as torchlie_so3

from ttp.geometry import so3_exp, so3_log

#: the batch size of the timed calls (divided by 100 under TTP_BENCH_SMOKE=1)
BATCH = 100_000
#: rotations used to compare gradients with ttp's
GRAD_BATCH = 64
DTYPES = {"float32": torch.float32, "float64": torch.float64}

Op = Callable[[torch.Tensor], torch.Tensor]


def _kornia_so3_exp(axis_angle: torch.Tensor) -> torch.Tensor:
    return So3.exp(axis_angle).matrix()


def _kornia_so3_log(rotation: torch.Tensor) -> torch.Tensor:
    return So3.from_matrix(rotation).log()


def _theseus_exp(axis_angle: torch.Tensor) -> torch.Tensor:
    return TheseusSO3.exp_map(axis_angle).tensor


def _theseus_log(rotation: torch.Tensor) -> torch.Tensor:
    return TheseusSO3(tensor=rotation).log_map()


EXP_IMPLS: dict[str, Op] = {
    "ttp": so3_exp,
    "kornia.conversions": axis_angle_to_rotation_matrix,
    "kornia.So3": _kornia_so3_exp,
    "theseus.SO3": _theseus_exp,
    "torchlie.functional": torchlie_so3.exp,
}
LOG_IMPLS: dict[str, Op] = {
    "ttp": so3_log,
    "kornia.conversions": rotation_matrix_to_axis_angle,
    "kornia.So3": _kornia_so3_log,
    "theseus.SO3": _theseus_log,
    "torchlie.functional": torchlie_so3.log,
}


def _gradient(fn: Op, inputs: torch.Tensor) -> torch.Tensor:
    """The gradient of ``fn(x).sum()`` at ``x = inputs`` (same shape as ``inputs``)."""
    x = inputs.detach().clone().requires_grad_(True)
    fn(x).sum().backward()
    return x.grad


def _tangent_part(rotation: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """(N, 3, 3) projection of a matrix gradient onto the tangent space at ``rotation``."""
    a = rotation.transpose(-1, -2) @ grad
    return rotation @ (0.5 * (a - a.transpose(-1, -2)))


def _nonfinite_rows(grad: torch.Tensor) -> torch.Tensor:
    return ~torch.isfinite(grad.flatten(1)).all(dim=1)


def _record_hard_angles(benchmark, fn: Op, inputs: torch.Tensor, extra=None) -> None:
    """Finite gradients at each of HARD_ANGLES (rows of ``inputs``), plus ``extra`` at pi."""
    bad = _nonfinite_rows(_gradient(fn, inputs)).tolist()
    bad_angles = [angle for angle, b in zip(HARD_ANGLES, bad, strict=True) if b]
    pi_ok = not bad[HARD_ANGLES.index(math.pi)]
    if extra is not None:
        extra_bad = bool(_nonfinite_rows(_gradient(fn, extra)).any())
        pi_ok = pi_ok and not extra_bad
        if extra_bad:
            bad_angles.append("pi (exact half turn)")
    benchmark.extra_info["grad_finite_at_0"] = not bad[HARD_ANGLES.index(0.0)]
    benchmark.extra_info["grad_finite_at_pi"] = pi_ok
    benchmark.extra_info["grad_nonfinite_angles"] = bad_angles


def _time_forward_backward(benchmark, fn: Op, inputs: torch.Tensor) -> None:
    x = inputs.detach().clone().requires_grad_(True)

    def step() -> None:
        x.grad = None
        fn(x).sum().backward()

    step()  # warm-up outside the measurement (allocator, lazy imports)
    benchmark(step)


def _setup(benchmark, op: str, impl: str, dtype_name: str, n: int) -> None:
    benchmark.group = f"{op} {dtype_name}"
    benchmark.extra_info.update({"impl": impl, "op": op, "dtype": dtype_name, "batch": n})


@pytest.mark.parametrize("impl", list(EXP_IMPLS))
@pytest.mark.parametrize("dtype_name", list(DTYPES))
def test_so3_exp(benchmark, bench_size, dtype_name: str, impl: str) -> None:
    """Axis-angle (N, 3) -> rotation matrix (N, 3, 3), forward + backward."""
    dtype, fn, n = DTYPES[dtype_name], EXP_IMPLS[impl], bench_size(BATCH)
    _setup(benchmark, "so3_exp", impl, dtype_name, n)
    generator = torch.Generator().manual_seed(0)
    axis_angle = random_axis_angles(n, generator=generator, dtype=dtype)  # (N, 3)

    with torch.no_grad():
        out = fn(axis_angle).double()
    reference = torch.from_numpy(Rotation.from_rotvec(axis_angle.double().numpy()).as_matrix())
    benchmark.extra_info["max_abs_err_vs_scipy"] = (out - reference).abs().max().item()

    head = axis_angle[:GRAD_BATCH]
    diff = (_gradient(fn, head) - _gradient(so3_exp, head)).abs().max().item()
    benchmark.extra_info["grad_diff_vs_ttp"] = diff
    hard = axis_angles_at(HARD_ANGLES, generator=generator, dtype=dtype)  # (len(HARD_ANGLES), 3)
    _record_hard_angles(benchmark, fn, hard)

    _time_forward_backward(benchmark, fn, axis_angle)


@pytest.mark.parametrize("impl", list(LOG_IMPLS))
@pytest.mark.parametrize("dtype_name", list(DTYPES))
def test_so3_log(benchmark, bench_size, dtype_name: str, impl: str) -> None:
    """Rotation matrix (N, 3, 3) -> axis-angle (N, 3), forward + backward."""
    dtype, fn, n = DTYPES[dtype_name], LOG_IMPLS[impl], bench_size(BATCH)
    _setup(benchmark, "so3_log", impl, dtype_name, n)
    generator = torch.Generator().manual_seed(0)
    rotation = random_rotations(n, generator=generator, dtype=dtype)  # (N, 3, 3)

    with torch.no_grad():
        out = fn(rotation).double()
    reference = torch.from_numpy(Rotation.from_matrix(rotation.double().numpy()).as_rotvec())
    # At angle pi, w and w (1 - 2 pi / |w|) are the same rotation; accept either.
    angle = reference.norm(dim=-1, keepdim=True)
    antipode = torch.where(angle > 0, reference * (1 - 2 * math.pi / angle), reference)
    err = torch.minimum((out - reference).abs().amax(-1), (out - antipode).abs().amax(-1))
    benchmark.extra_info["max_abs_err_vs_scipy"] = err.max().item()

    head = rotation[:GRAD_BATCH]
    grad, grad_ttp = _gradient(fn, head), _gradient(so3_log, head)
    tangent, tangent_ttp = _tangent_part(head, grad), _tangent_part(head, grad_ttp)
    # 0: the gradient lies in the tangent space (Riemannian, as theseus returns it); else Euclidean
    benchmark.extra_info["grad_normal_part"] = (grad - tangent).abs().max().item()
    benchmark.extra_info["grad_tangent_diff_vs_ttp"] = (tangent - tangent_ttp).abs().max().item()
    hard = rotations_at(HARD_ANGLES, generator=generator, dtype=dtype)  # (len(HARD_ANGLES), 3, 3)
    half_turn = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype))[None]  # (1, 3, 3)
    _record_hard_angles(benchmark, fn, hard, extra=half_turn)

    _time_forward_backward(benchmark, fn, rotation)
