"""Non-rigid structure from motion from 2D tracks: ``ttp.nrsfm.fit`` on a file of tracks.

Every frame's 3D shape and weak-perspective camera from the tracks of P points over F frames,
with the method's defaults (factorisation cameras, Dai, Li & He's nuclear-norm shapes, a
K-mode shape model refined through ``ttp.solvers.PoseDeformSolver``; ``docs/nrsfm.rst``).

Input (``ttp.data.load_tracks``): a ``.mat`` or ``.npz`` file with ``W`` (2F x P, frame f is
rows 2f, 2f+1, or F x P x 2) and optionally the ground truth ``S`` (3F x P or F x P x 3), as in
the Akhter et al. sequences of ``../shared/data/nrsfm``; a ``.npy`` array ``W``; or a ``.csv``
of ``frame,point,x,y`` rows. NaN (or an absent CSV row) marks a missing entry. Without a
file, a synthetic sequence (a turning camera looking at a low-rank deforming shape) is made.

Output (``--out FILE.npz``): ``shapes`` (F, P, 3) each frame's shape in the object frame (the
frame in which most points move least), in the units of W (scale applied, centroid removed);
``shapes_camera`` (F, P, 3) the same in the camera frame (x, y the fitted model's projections, W
up to the residual; z the depth); ``rotations`` (F, 3, 3), ``translations``, ``scales``,
``coefficients``, ``converged``, ``template``, ``basis``, ``frame_rotations`` (F, 3, 3: the
model's frame to the object frame), the refinement's ``loss`` history, a JSON ``summary`` and,
when S is given, ``e3d`` and ``e3d_camera`` (``ttp.metrics.nrsfm_error``), which are also
printed. ``--points-dir DIR`` also writes a point cloud per frame (``frame_0000.ply``, or
``.obj`` with ``--points-format obj``); ``--png-dir DIR`` a picture per ``--png-every`` frames,
``--gif FILE.gif`` an animation of the same frames.

Run:
    python examples/nrsfm.py ../shared/data/nrsfm/stretch.mat --k 11 --out results/stretch.npz
    python examples/nrsfm.py tracks.csv --out results/mine.npz   # K chosen automatically
    python examples/nrsfm.py --out results/synthetic.npz        # synthetic sequence
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from ttp.data import load_tracks
from ttp.geometry import WeakPerspectiveCamera, save_points, so3_exp
from ttp.metrics import nrsfm_error
from ttp.models import atomic_save_figure, atomic_write, check_writable_directory
from ttp.nrsfm import DeformableShapeModel, fit


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("input", nargs="?", type=Path, help=".mat, .npz, .npy or .csv tracks")
    parser.add_argument("--k", type=int, default=None, help="modes K (default: chosen)")
    parser.add_argument("--iterations", type=int, default=30, help="refinement evaluations")
    parser.add_argument("--gamma", type=float, default=1e-3, help="dimensionless ridge weight")
    parser.add_argument("--rank", type=int, default=None, help="factorisation rank")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", type=Path, default=None, help="output FILE.npz")
    parser.add_argument("--points-dir", type=Path, default=None, help="a point cloud per frame")
    parser.add_argument("--points-format", choices=("ply", "obj"), default="ply")
    parser.add_argument("--png-dir", type=Path, default=None, help="pictures of the frames")
    parser.add_argument("--gif", type=Path, default=None, help="an animation, FILE.gif")
    parser.add_argument("--png-every", type=int, default=10, help="picture every N-th frame")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--frames", type=int, default=120, help="synthetic: number of frames")
    parser.add_argument("--points", type=int, default=30, help="synthetic: number of points")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args()
    if args.out is not None and args.out.suffix != ".npz":  # np.savez would append it
        args.out = args.out.with_name(args.out.name + ".npz")
    if args.gif is not None and args.gif.suffix.lower() != ".gif":
        parser.error(f"--gif: expected a FILE.gif, got {str(args.gif)!r}")
    for name in ("out", "gif", "points_dir", "png_dir"):  # before any work
        path = getattr(args, name)
        if path is not None:
            try:
                check_writable_directory(path.parent if name in ("out", "gif") else path)
            except OSError as error:
                parser.error(f"--{name.replace('_', '-')}: {error}")
    for name, least in (("png_every", 1), ("threads", 1), ("frames", 2), ("points", 4)):
        value = getattr(args, name)
        if value is not None and value < least:
            parser.error(f"--{name.replace('_', '-')}: expected an int >= {least}, got {value}")
    return args


def synthetic_sequence(frames: int, points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(F, P, 2) tracks and (F, P, 3) shapes: a camera turning 5 degrees per frame about a
    tilted vertical axis views a shape deforming smoothly in a 2-mode basis (orthographic,
    like the Akhter et al. sequences)."""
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
    axis = torch.tensor([0.2, 1.0, 0.0], dtype=torch.float64)
    rotation = so3_exp(torch.deg2rad(5.0 * t)[:, None] * axis / axis.norm())
    zeros, ones = (
        torch.zeros(frames, 2, dtype=torch.float64),
        torch.ones(frames, dtype=torch.float64),
    )
    camera = WeakPerspectiveCamera(rotation, zeros, ones)
    return camera.project(shapes).numpy(), shapes.numpy()


def read_input(args: argparse.Namespace) -> tuple[str, np.ndarray, np.ndarray | None]:
    """The sequence's name, its (F, P, 2) tracks and (F, P, 3) ground truth or None."""
    if args.input is None:
        return "synthetic", *synthetic_sequence(args.frames, args.points, args.seed)
    try:
        tracks = load_tracks(args.input)
    except (OSError, ValueError) as error:
        raise SystemExit(f"input: {error}") from None
    return args.input.stem, tracks.points2d(), tracks.shapes()


def frame_figure(shapes: torch.Tensor, f: int, lo: float, hi: float):
    """A front and a side view of frame ``f``'s object-frame shape, on axes ``[lo, hi]``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(6, 3))
    views = (((0, 1), "front (x, y)"), ((2, 1), "side (z, y)"))
    for ax, ((i, j), title) in zip(axes, views, strict=True):
        ax.scatter(shapes[f, :, i], -shapes[f, :, j], s=8)
        ax.set(xlim=(lo, hi), ylim=(lo, hi), aspect="equal", title=title, xticks=[], yticks=[])
    fig.suptitle(f"frame {f}")
    return fig


def save_pictures(shapes: torch.Tensor, directory: Path, every: int) -> None:
    """A picture of every ``every``-th frame, ``directory/frame_0000.png`` and so on."""
    import matplotlib.pyplot as plt

    lo, hi = float(shapes.min()), float(shapes.max())
    for f in range(0, shapes.shape[0], every):
        fig = frame_figure(shapes, f, lo, hi)
        atomic_save_figure(fig, directory / f"frame_{f:04d}.png")
        plt.close(fig)


def save_animation(shapes: torch.Tensor, path: Path, every: int) -> None:
    """The pictures of :func:`save_pictures` as one looping GIF, 10 pictures a second."""
    import matplotlib.pyplot as plt
    from PIL import Image

    lo, hi = float(shapes.min()), float(shapes.max())
    pictures = []
    for f in range(0, shapes.shape[0], every):
        fig = frame_figure(shapes, f, lo, hi)
        fig.canvas.draw()
        pictures.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB"))
        plt.close(fig)
    atomic_write(
        path,
        lambda file: pictures[0].save(
            file, format="GIF", save_all=True, append_images=pictures[1:], duration=100, loop=0
        ),
        binary=True,
    )


def main() -> None:
    args = parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    name, points2d, truth = read_input(args)
    u = torch.as_tensor(points2d, dtype=torch.float64, device=args.device)
    frames, n = u.shape[:2]
    missing = int((~torch.isfinite(u).all(-1)).sum())
    print(f"{name}: {frames} frames, {n} points, {missing} missing")

    result = fit(
        u,
        args.k,
        gamma=args.gamma,
        iterations=args.iterations,
        rank=args.rank,
        generator=torch.Generator().manual_seed(args.seed),
        progress=not args.no_progress,
    )
    print(
        f"K={result.num_modes}{' (chosen)' if args.k is None else ''}, rank {result.rank}, "
        f"{result.seconds:.1f} s, final loss {result.history.loss[-1]:.3e}, converged "
        f"{int(result.converged.sum())}/{frames}"
    )
    arrays = {
        "shapes": result.shapes,
        "shapes_camera": result.shapes_camera,
        "rotations": result.rotation,
        "translations": result.translation,
        "scales": result.scale,
        "coefficients": result.coefficients,
        "converged": result.converged,
        "template": result.template,
        "basis": result.basis,
        "frame_rotations": result.frame_rotation,
        "loss": torch.tensor(result.history.loss),
    }
    summary = {
        "sequence": name,
        "frames": frames,
        "points": n,
        "missing": missing,
        "k": result.num_modes,
        "rank": result.rank,
        "iterations": len(result.history.loss),
        "seconds": round(result.seconds, 2),
        "threads": torch.get_num_threads(),
        "loss": result.history.loss[-1],
        "options": {k: str(v) for k, v in vars(args).items()},
    }
    if truth is not None:
        truth = torch.as_tensor(truth, dtype=torch.float64, device=args.device)
        for key, shapes in (("e3d", result.shapes), ("e3d_camera", result.shapes_camera)):
            arrays[key] = nrsfm_error(shapes, truth)
            summary[key] = float(arrays[key])
        print(
            f"e3D = {summary['e3d']:.4f} (object frame; camera frame: "
            f"{summary['e3d_camera']:.4f}, the one to compare where the camera is fixed, as in "
            "dance)"
        )
    if args.out is not None:
        arrays = {k: v.detach().cpu().numpy() for k, v in arrays.items()}
        atomic_write(
            args.out, lambda f: np.savez(f, summary=json.dumps(summary), **arrays), binary=True
        )
        print(f"wrote {args.out}")
    if args.points_dir is not None:
        for f in range(frames):
            save_points(args.points_dir / f"frame_{f:04d}.{args.points_format}", result.shapes[f])
        print(f"wrote {frames} point clouds to {args.points_dir}")
    if args.png_dir is not None:
        save_pictures(result.shapes.cpu(), args.png_dir, args.png_every)
        print(f"wrote pictures to {args.png_dir}")
    if args.gif is not None:
        save_animation(result.shapes.cpu(), args.gif, args.png_every)
        print(f"wrote {args.gif}")


if __name__ == "__main__":
    main()
