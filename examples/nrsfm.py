"""Non-rigid structure from motion from 2D tracks with ttp's pose-and-deformation solver.

A template and a K-mode deformation basis are learned for the sequence by gradient descent
through :class:`ttp.solvers.PoseDeformSolver` (each frame's camera and coefficients are solved
inside), starting from a rigid factorisation: :func:`ttp.models.fit_shape_model`. See
``docs/nrsfm.rst`` for the method and the benchmark results.

Input: a ``.mat`` or ``.npz`` file with ``W`` (2F x P, frame f is rows 2f, 2f+1; NaN entries
are missing points) and optionally ``S`` (3F x P ground truth, frame f is rows 3f..3f+2), as in
the Akhter et al. sequences of ``../shared/data/nrsfm``. Without a file, a synthetic sequence
(a turning camera looking at a low-rank deforming shape) is generated, so the script runs on a
fresh machine.

The options of each result in ``docs/nrsfm.rst`` are listed there (e.g. drink: ``--k 5
--rank 15 --gamma 1e-4 --init factorization --camera-prior 0.1 --iterations 30``).

Output (``--out FILE.npz``): ``shapes`` (F, P, 3) each frame's shape in the object frame, in the
units of W (scale applied, centroid removed); ``shapes_camera`` (F, P, 3) the same shape in the
camera frame (x, y match W up to the residual, z is depth); ``rotations`` (F, 3, 3); the
template, basis, coefficients, scales, translations, the loss history and, when S is given,
``e3d`` (``ttp.metrics.nrsfm_error``, the benchmark's protocol, on ``shapes``) and
``e3d_camera`` (the same on ``shapes_camera``), which are also printed.

Run:
    python examples/nrsfm.py ../shared/data/nrsfm/stretch.mat --k 4 --out results/stretch.npz
    python examples/nrsfm.py --out results/synthetic.npz   # synthetic sequence
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from ttp.data import load_tracks
from ttp.geometry import WeakPerspectiveCamera, so3_exp
from ttp.metrics import nrsfm_error, stack_frames
from ttp.models import (
    DeformableShapeModel,
    atomic_write,
    camera_frame_shapes,
    check_writable_directory,
    fit_shape_model,
    object_frame_shapes,
)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("input", nargs="?", type=Path, help=".mat or .npz with W (and S)")
    parser.add_argument("--k", type=int, default=4, help="number of deformation modes K")
    parser.add_argument("--iterations", type=int, default=100, help="cost evaluations")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--gamma", type=float, default=1e-3, help="dimensionless ridge weight")
    parser.add_argument("--rank", type=int, default=None, help="rank of the initial factorisation")
    parser.add_argument(
        "--init",
        default="rigid",
        choices=("rigid", "factorization"),
        help="start from the rigid template, or from all modes fitted with the factorisation's "
        "cameras fixed",
    )
    parser.add_argument(
        "--schedule",
        default="incremental",
        choices=("incremental", "joint"),
        help="add modes one at a time (init rigid), or all at once",
    )
    parser.add_argument(
        "--camera-prior",
        type=float,
        default=0.0,
        help="weight tying the solved rotations to the factorisation's",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output FILE.npz (.npz is added when missing)"
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--frames", type=int, default=120, help="synthetic: number of frames")
    parser.add_argument("--points", type=int, default=30, help="synthetic: number of points")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args()
    if args.out is not None:  # before any work; np.savez would append .npz, so add it here
        if args.out.suffix != ".npz":
            args.out = args.out.with_name(args.out.name + ".npz")
        try:
            check_writable_directory(args.out.parent)
        except OSError as error:
            parser.error(f"--out: {error}")
    return args


def synthetic_sequence(frames: int, points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """W (2F x P) and S (3F x P): a camera turning 5 degrees per frame about the vertical axis
    views a shape deforming smoothly in a 2-mode gauge-free basis (orthographic, like the
    Akhter et al. sequences)."""
    g = torch.Generator().manual_seed(seed)
    kw = {"generator": g, "dtype": torch.float64}
    truth = DeformableShapeModel(
        torch.randn(points, 3, **kw) * torch.tensor([0.5, 1.0, 0.4], dtype=torch.float64),
        torch.randn(2, points, 3, **kw),
    )
    template, basis = truth.normalized_template().detach(), truth.normalized_basis().detach()
    t = torch.arange(frames, dtype=torch.float64)
    coefficients = 0.3 * torch.stack([torch.sin(2 * math.pi * t / 50), torch.cos(t / 13)], -1)
    shapes = template + torch.einsum("knd,fk->fnd", basis, coefficients)
    angle = torch.deg2rad(5.0 * t)
    axis = torch.stack([0.2 * torch.ones_like(t), torch.ones_like(t), torch.zeros_like(t)], -1)
    rotation = so3_exp(angle[:, None] * axis / axis.norm(dim=-1, keepdim=True))
    camera = WeakPerspectiveCamera(
        rotation,
        torch.zeros(frames, 2, dtype=torch.float64),
        torch.ones(frames, dtype=torch.float64),
    )
    W = camera.project(shapes).transpose(1, 2).reshape(2 * frames, points)
    S = shapes.transpose(1, 2).reshape(3 * frames, points)
    return W.numpy(), S.numpy()


def read_input(args: argparse.Namespace) -> tuple[str, np.ndarray, np.ndarray | None]:
    """The sequence's name, W (2F x P) and S (3F x P) or None: from --input, or synthetic."""
    if args.input is None:
        W, S = synthetic_sequence(args.frames, args.points, args.seed)
        return "synthetic", W, S
    try:
        tracks = load_tracks(args.input)
    except (OSError, ValueError) as error:
        raise SystemExit(f"input: {error}") from None
    return args.input.stem, tracks.W, tracks.S


def fit(args: argparse.Namespace, points2d: torch.Tensor, visibility: torch.Tensor):
    """The fitted model, its history, the final solve and the seconds it all took."""
    start = time.perf_counter()
    model, history = fit_shape_model(
        points2d,
        visibility,
        num_modes=args.k,
        iterations=args.iterations,
        gamma=args.gamma,
        rank=args.rank,
        init=args.init,
        schedule=args.schedule,
        camera_prior=args.camera_prior,
        generator=torch.Generator().manual_seed(args.seed),
        progress=not args.no_progress,
    )
    with torch.no_grad():
        out = model.solve(points2d, visibility)
    return model, history, out, time.perf_counter() - start


def main() -> None:
    args = parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    name, W, S = read_input(args)
    points2d = stack_frames(torch.as_tensor(W, dtype=torch.float64), 2)  # (F, P, 2)
    visibility = torch.isfinite(points2d).all(-1).to(torch.float64)
    points2d, visibility = points2d.to(device), visibility.to(device)
    frames, n = visibility.shape
    print(f"{name}: {frames} frames, {n} points, {int((visibility == 0).sum())} missing")

    model, history, out, seconds = fit(args, points2d, visibility)
    shapes, shapes_camera = object_frame_shapes(out), camera_frame_shapes(out)
    print(
        f"K={args.k}, {len(history.loss)} evaluations, {seconds:.1f} s, final loss "
        f"{history.loss[-1]:.3e}, converged {int(out.converged.sum())}/{frames}"
    )
    result = {
        "shapes": shapes,
        "shapes_camera": shapes_camera,
        "rotations": out.rotation,
        "translations": out.translation,
        "scales": out.scale,
        "coefficients": out.coefficients,
        "converged": out.converged,
        "template": model.normalized_template(),
        "basis": model.normalized_basis(),
        "loss": torch.tensor(history.loss),
    }
    summary = {
        "sequence": name,
        "frames": frames,
        "points": n,
        "k": args.k,
        "iterations": len(history.loss),
        "seconds": round(seconds, 2),
        "threads": torch.get_num_threads(),
        "loss": history.loss[-1],
        "options": {k: str(v) for k, v in vars(args).items()},
    }
    if S is not None:
        ground_truth = stack_frames(torch.as_tensor(S, dtype=torch.float64), 3).to(device)
        e3d = nrsfm_error(shapes, ground_truth)
        e3d_camera = nrsfm_error(shapes_camera, ground_truth)
        result["e3d"], result["e3d_camera"] = e3d, e3d_camera
        summary["e3d"], summary["e3d_camera"] = float(e3d), float(e3d_camera)
        print(
            f"e3D = {float(e3d):.4f} (object frame; camera frame: {float(e3d_camera):.4f}, "
            "the one to compare where the camera is fixed, as in dance)"
        )
    if args.out is not None:
        arrays = {k: v.detach().cpu().numpy() for k, v in result.items()}
        atomic_write(
            args.out, lambda f: np.savez(f, summary=json.dumps(summary), **arrays), binary=True
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
