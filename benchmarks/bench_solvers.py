r"""Speed and accuracy of the pose-and-deformation solve, forward + backward, against its peers.

Per sample the problem is :math:`l(R, t, s, c) = \sum_i v_i \|u_i - (s (R (T_i + B_i c))_{xy} +
t)\|^2 + \gamma \|c\|^2` with ``u`` (B, N, 2), ``T`` (N, 3), ``basis`` (K, N, 3), B in {1, 8, 64},
N = 642 (the stretched icosphere of ``tests/solvers/solver_builders.py``), K = 16 (its
identifiable basis, RMS 0.1), ``gamma = 1e-2``, float32: c ~ N(0, 1), uniformly random
rotations, scales uniform in [0.3, 0.8], translations 0.2 N(0, 1), ``u`` the projection plus
0.005 N(0, 1) noise, all visibilities 1. Each benchmark times one solve and
``torch.autograd.grad`` of the sum of squares of the rotation, translation, scale and
coefficient outputs with respect to ``u``, ``T`` and ``basis``. One pytest-benchmark group per B
(``pose_deform B=<B>``) holds every implementation, so the ratios come from the same run
(``python benchmarks/compare.py results/bench_solvers.json`` prints them;
``python benchmarks/bench_solvers.py results/bench_solvers.json`` prints the accuracies):

- ``ttp``: ``PoseDeformSolver(gamma=1e-2)``, the default (joint LM, native backend);
- ``ttp.theseus``: ``PoseDeformSolver(gamma=1e-2, backend="theseus")`` (skipped when
  ``ttp.solvers.theseus_backend`` is absent);
- ``original_ttp``: ``peers_solvers.original_ttp_solve``, the original TTP layer (4 alternations
  of a batch-wide LBFGS pose solve with scale and centre fixed to the std and mean of ``u``, and
  a ridge solve; double-backward Hessian implicit backward), from a random rotation;
- ``theseus.AutoDiffLM``: ``peers_solvers.TheseusAutoDiffSolver``, a straightforward theseus
  ``AutoDiffCostFunction`` + ``LevenbergMarquardt`` (50 iterations, implicit backward), from the
  same random rotation.

The slow peers run ``benchmark.pedantic`` with 1-3 rounds. At B=64 a ``theseus.AutoDiffLM``
round is abandoned once it passes 60 s; the skip and its reason land in the JSON's
``"skipped"`` list.

``test_pose_deform_scaling`` times the default ``ttp`` solve alone at N = 162, 642 and 2562
(subdivisions 2, 3, 4 of the same icosphere) and B in {1, 8, 64}, group ``ttp scaling N=<N> B=<B>``.

``extra_info`` of the ``ttp`` benchmarks (and ``original_ttp``'s ``aten_ops``), from one more
call outside the timing: ``aten_ops``, the aten operator calls of one forward + backward
(torch.profiler events, nested calls and views included; the layer is bound by dispatch, so
its time follows this count), and ``iterations_mean`` / ``iterations_max``, the solver's own
iteration counts on the problem.

``extra_info`` of each benchmark (from the outputs of the timed call, evaluated by one common
float64 function): ``rot_err_median_deg``, ``rot_err_max_deg``, ``frac_rot_err_within_2deg``
against the ground truth; ``mean_cost`` (the mean over the batch of ``l`` at the outputs) next to
``mean_cost_ground_truth`` (at the true parameters) and ``mean_cost_joint_min`` (the float64
``ttp`` solution, the joint minimum to rounding); ``grads_finite``.

``TTP_BENCH_SMOKE=1``: B = 1, N = 42 (subdivisions 1), K = 2, one round each, 5 theseus
iterations.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import pytest
import torch

# conftest.py puts tests/ on sys.path under pytest; this does it for `python bench_solvers.py`
_TESTS = str(Path(__file__).resolve().parents[1] / "tests")
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)

from peers_solvers import RoundTimeout, TheseusAutoDiffSolver, original_ttp_solve  # noqa: E402
from solvers.solver_builders import (  # noqa: E402
    icosphere_template,
    identifiable_basis,
    random_cameras,
)

from ttp.geometry import random_rotation  # noqa: E402
from ttp.solvers import PoseDeformSolver  # noqa: E402


def _smoke() -> bool:
    """``TTP_BENCH_SMOKE`` as ``conftest.smoke_mode`` reads it."""
    return os.environ.get("TTP_BENCH_SMOKE", "0") not in ("", "0")


SMOKE = _smoke()
BATCHES = (1,) if SMOKE else (1, 8, 64)
SUBDIVISIONS = 1 if SMOKE else 3  # 42 or 642 vertices
#: the template sizes of the scaling benchmark: 162, 642 and 2562 vertices (42 in smoke runs)
SCALING_SUBDIVISIONS = (1,) if SMOKE else (2, 3, 4)
MODES = 2 if SMOKE else 16
GAMMA = 1e-2
NOISE = 0.005
DTYPE = torch.float32
THESEUS_ITERATIONS = 5 if SMOKE else 50
#: a theseus.AutoDiffLM round at these batch sizes is abandoned past this many seconds
ROUND_DEADLINE_S = {64: 60.0}
HAS_THESEUS_BACKEND = importlib.util.find_spec("ttp.solvers.theseus_backend") is not None

#: skipped benchmarks, written to the JSON's "skipped" list by _SkipRecorder
SKIPPED: list[dict] = []


class Problem(NamedTuple):
    u: torch.Tensor  # (B, N, 2)
    visibility: torch.Tensor  # (B, N)
    template: torch.Tensor  # (N, 3)
    basis: torch.Tensor  # (K, N, 3)
    rotation: torch.Tensor  # (B, 3, 3) ground truth
    translation: torch.Tensor  # (B, 2)
    scale: torch.Tensor  # (B,)
    coefficients: torch.Tensor  # (B, K)
    initial_rotation: torch.Tensor  # (B, 3, 3) random start of the peers
    joint_min_cost: torch.Tensor  # (B,) l at the float64 ttp solution


@functools.cache
def make_problem(batch: int, seed: int = 0, subdivisions: int = SUBDIVISIONS) -> Problem:
    """The benchmark problem for ``batch`` (built in float64, rounded to float32) on the
    icosphere of ``subdivisions`` (642 vertices at 3)."""
    g = torch.Generator().manual_seed(seed)
    T = icosphere_template(subdivisions=subdivisions)
    basis = identifiable_basis(T, MODES, generator=g)
    c = torch.randn(batch, MODES, generator=g, dtype=torch.float64)
    R, t, s = random_cameras(batch, generator=g, scale_range=(0.3, 0.8), translation_std=0.2)
    X = T + torch.einsum("knd,bk->bnd", basis, c)
    u = s[:, None, None] * (X @ R.transpose(-1, -2))[..., :2] + t[:, None]
    u = u + NOISE * torch.randn(u.shape, generator=g, dtype=torch.float64)
    R0 = random_rotation(batch, generator=g, dtype=torch.float64)
    v = torch.ones(batch, T.shape[0], dtype=torch.float64)
    cast = [x.to(DTYPE) for x in (u, v, T, basis, R, t, s, c, R0)]
    # the joint minimum of the float32 problem, solved in float64
    u64, v64, T64, B64 = (x.double() for x in cast[:4])
    ref = PoseDeformSolver(gamma=GAMMA)(u64, T64, B64, v64)
    joint_min = cost(cast, ref.rotation, ref.translation, ref.scale, ref.coefficients)
    return Problem(*cast, joint_min)


def cost(
    problem: Problem | list[torch.Tensor],
    rotation: torch.Tensor,
    translation: torch.Tensor,
    scale: torch.Tensor,
    coefficients: torch.Tensor,
) -> torch.Tensor:
    """(B,) ``l`` at the given parameters, in float64 (the common yardstick of every peer)."""
    u, v, T, basis = (x.detach().double() for x in problem[:4])
    R, t, s, c = (x.detach().double() for x in (rotation, translation, scale, coefficients))
    X = T + torch.einsum("knd,bk->bnd", basis, c)
    r = u - (s[:, None, None] * (X @ R.transpose(-1, -2))[..., :2] + t[:, None])
    return (v * (r * r).sum(-1)).sum(-1) + GAMMA * (c * c).sum(-1)


def rotation_error_deg(rotation: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B,) the angle of ``rotation^T truth`` in degrees (``rotation`` re-orthonormalised)."""
    U, _, Vh = torch.linalg.svd(rotation.detach().double())
    R = U @ Vh
    cos = ((R.transpose(-1, -2) @ truth.double()).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.acos(cos.clamp(-1, 1)))


def accuracy(problem: Problem, outputs: tuple[torch.Tensor, ...], grads) -> dict:
    """The ``extra_info`` accuracy fields for the outputs ``(R, t, s, c)`` of one call."""
    err = rotation_error_deg(outputs[0], problem.rotation)
    truth = cost(
        problem, problem.rotation, problem.translation, problem.scale, problem.coefficients
    )
    return {
        "rot_err_median_deg": err.median().item(),
        "rot_err_max_deg": err.max().item(),
        "frac_rot_err_within_2deg": (err <= 2).double().mean().item(),
        "mean_cost": cost(problem, *outputs).mean().item(),
        "mean_cost_ground_truth": truth.mean().item(),
        "mean_cost_joint_min": problem.joint_min_cost.mean().item(),
        "grads_finite": all(bool(torch.isfinite(g).all()) for g in grads),
    }


def dispatch_profile(step: Callable[[], object]) -> dict:
    """``{"aten_ops": n}``: the aten operator calls (torch.profiler events, nested calls and
    views included) of one call of ``step``, which the layer's time follows where it is bound
    by dispatch rather than arithmetic."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    return {"aten_ops": sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))}


def iteration_counts(problem: Problem, backend: str) -> dict:
    """The solver's own iteration counts on ``problem`` (mean and max over the batch)."""
    out = PoseDeformSolver(gamma=GAMMA, backend=backend)(
        problem.u, problem.template, problem.basis, problem.visibility
    )
    it = out.iterations.double()
    return {"iterations_mean": it.mean().item(), "iterations_max": int(it.max().item())}


Solve = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
]


def _ttp(backend: str) -> Callable[[Problem], Solve]:
    def build(problem: Problem) -> Solve:
        solver = PoseDeformSolver(gamma=GAMMA, backend=backend)

        def solve(u, v, T, basis):
            out = solver(u, T, basis, v)
            return out.rotation, out.translation, out.scale, out.coefficients

        return solve

    return build


def _original(problem: Problem) -> Solve:
    def solve(u, v, T, basis):
        return original_ttp_solve(u, v, T, basis, GAMMA, problem.initial_rotation)

    return solve


def _theseus_autodiff(problem: Problem) -> Solve:
    batch, n, _ = problem.u.shape
    solver = TheseusAutoDiffSolver(
        batch, n, MODES, GAMMA, dtype=DTYPE, max_iterations=THESEUS_ITERATIONS
    )
    deadline = ROUND_DEADLINE_S.get(batch)

    def solve(u, v, T, basis):
        return solver(u, v, T, basis, problem.initial_rotation, deadline_s=deadline)

    return solve


def forward_backward(solve: Solve, problem: Problem) -> Callable[[], tuple]:
    """The timed call: one solve and the gradient of the sum of squares of its outputs with
    respect to ``u``, the template and the basis; returns ``(outputs, gradients)``."""
    u, T, basis = (
        x.clone().requires_grad_(True) for x in (problem.u, problem.template, problem.basis)
    )

    def step():
        R, t, s, c = solve(u, problem.visibility, T, basis)
        loss = R.square().sum() + t.square().sum() + s.square().sum() + c.square().sum()
        grads = torch.autograd.grad(loss, (u, T, basis))
        return (R.detach(), t.detach(), s.detach(), c.detach()), grads

    return step


class Impl(NamedTuple):
    build: Callable[[Problem], Solve]
    #: None: pytest-benchmark's calibration; else pedantic (rounds, warmup rounds) by batch
    pedantic: dict[int, tuple[int, int]] | None


IMPLS = {
    "ttp": Impl(_ttp("native"), None),
    "ttp.theseus": Impl(_ttp("theseus"), None),
    "original_ttp": Impl(_original, {1: (3, 1), 8: (3, 1), 64: (3, 1)}),
    "theseus.AutoDiffLM": Impl(_theseus_autodiff, {1: (2, 0), 8: (1, 0), 64: (1, 0)}),
}


class _SkipRecorder:
    """Adds the benchmarks skipped here to the JSON (``"skipped"``: impl, group, reason)."""

    @staticmethod
    def pytest_benchmark_update_json(config, benchmarks, output_json):
        if SKIPPED:
            output_json.setdefault("skipped", []).extend(SKIPPED)


_RECORDER = _SkipRecorder()


@pytest.fixture(scope="module", autouse=True)
def _record_skips(request: pytest.FixtureRequest):
    manager = request.config.pluginmanager
    if not manager.is_registered(_RECORDER):
        manager.register(_RECORDER, "bench_solvers_skips")
    return None


def _skip(impl: str, batch: int, reason: str):
    SKIPPED.append({"impl": impl, "group": f"pose_deform B={batch}", "reason": reason})
    pytest.skip(reason)


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("batch", BATCHES)
def test_pose_deform(benchmark, impl: str, batch: int) -> None:
    if impl == "ttp.theseus" and not HAS_THESEUS_BACKEND:
        _skip(impl, batch, "ttp.solvers.theseus_backend is absent")
    benchmark.group = f"pose_deform B={batch}"
    problem = make_problem(batch)
    spec = IMPLS[impl]
    solve = spec.build(problem)
    step = forward_backward(solve, problem)

    benchmark.extra_info.update(
        impl=impl,
        batch=batch,
        num_points=problem.u.shape[1],
        num_modes=MODES,
        dtype=str(DTYPE).removeprefix("torch."),
    )
    try:
        if spec.pedantic is None:
            outputs, grads = benchmark(step)
        else:
            rounds, warmup = (1, 0) if SMOKE else spec.pedantic[batch]
            benchmark.extra_info["rounds"] = rounds
            outputs, grads = benchmark.pedantic(
                step, rounds=rounds, iterations=1, warmup_rounds=warmup
            )
    except RoundTimeout as timeout:
        _skip(impl, batch, f"one round exceeds {ROUND_DEADLINE_S[batch]:.0f} s ({timeout})")
    benchmark.extra_info.update(accuracy(problem, outputs, grads))
    if impl in ("ttp", "ttp.theseus", "original_ttp"):  # one more call, outside the timing
        benchmark.extra_info.update(dispatch_profile(step))
    if impl.startswith("ttp"):
        benchmark.extra_info.update(iteration_counts(problem, impl.partition(".")[2] or "native"))


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("subdivisions", SCALING_SUBDIVISIONS)
def test_pose_deform_scaling(benchmark, subdivisions: int, batch: int) -> None:
    """How the default solve's time, operator calls and iterations grow with B and N."""
    problem = make_problem(batch, subdivisions=subdivisions)
    n = problem.u.shape[1]
    benchmark.group = f"ttp scaling N={n} B={batch}"
    step = forward_backward(_ttp("native")(problem), problem)
    benchmark.extra_info.update(impl="ttp", batch=batch, num_points=n, num_modes=MODES)
    benchmark(step)
    benchmark.extra_info.update(dispatch_profile(step))
    benchmark.extra_info.update(iteration_counts(problem, "native"))


# ------------------------------------------------------------------------------------------------


def format_accuracy(report: dict) -> str:
    """Per group: each impl's median time, rotation errors and mean cost (from ``extra_info``)."""
    lines = []
    groups: dict[str, list[dict]] = {}
    for entry in report["benchmarks"]:
        groups.setdefault(entry["group"], []).append(entry)
    header = (
        f"{'impl':<20}{'median':>12}{'rot med':>9}{'rot max':>9}{'<=2deg':>8}"
        f"{'mean l':>11}{'l joint min':>13}{'l truth':>10}{'grads':>7}{'ops':>8}{'iters':>7}"
    )
    scaling = []
    for group, entries in groups.items():
        if group.startswith("ttp scaling"):
            scaling += entries
            continue
        lines += ["", f"== {group}", header]
        for e in sorted(entries, key=lambda e: e["stats"]["median"]):
            i = e["extra_info"]
            lines.append(
                f"{i['impl']:<20}{e['stats']['median'] * 1e3:>9.1f} ms"
                f"{i['rot_err_median_deg']:>9.3f}{i['rot_err_max_deg']:>9.3f}"
                f"{i['frac_rot_err_within_2deg']:>8.2f}{i['mean_cost']:>11.5f}"
                f"{i['mean_cost_joint_min']:>13.5f}{i['mean_cost_ground_truth']:>10.5f}"
                f"{'ok' if i['grads_finite'] else 'NaN':>7}"
                f"{i.get('aten_ops', ''):>8}{_iterations(i):>7}"
            )
    if scaling:
        lines += ["", "== ttp scaling", f"{'N':>6}{'B':>5}{'median':>12}{'ops':>8}{'iters':>7}"]
        for e in sorted(
            scaling, key=lambda e: (e["extra_info"]["num_points"], e["extra_info"]["batch"])
        ):
            i = e["extra_info"]
            lines.append(
                f"{i['num_points']:>6}{i['batch']:>5}{e['stats']['median'] * 1e3:>9.1f} ms"
                f"{i['aten_ops']:>8}{_iterations(i):>7}"
            )
    for skipped in report.get("skipped", []):
        lines.append(f"skipped {skipped['impl']} in {skipped['group']}: {skipped['reason']}")
    return "\n".join(lines[1:])


def _iterations(info: dict) -> str:
    """``mean/max`` iterations, or empty for a peer that does not report them."""
    if "iterations_mean" not in info:
        return ""
    return f"{info['iterations_mean']:.1f}/{info['iterations_max']}"


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} results/bench_solvers.json")
    print(format_accuracy(json.loads(Path(sys.argv[1]).read_text())))
