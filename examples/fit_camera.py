"""Recover a camera from a target silhouette by gradient descent through the soft rasteriser.

The analogue of PyTorch3D's "camera position optimization" tutorial: render the silhouette
of a mesh from a target view (elevation 50 degrees), start from another view, and descend on
the squared difference of the soft silhouettes (:func:`ttp.render.soft_silhouette`, sigma
1e-4, 256 x 256) with Adam over the camera's rotation (axis-angle, about the start),
translation and log-scale. ttp's camera is weak-perspective where the tutorial's is
perspective; the mesh is framed so that its silhouette covers ``--coverage`` of the image.

Run: ``python examples/fit_camera.py --out results/fit_camera`` (the procedural bird of
:func:`ttp.data.bird_template`), or ``--mesh ../shared/data/templates/teapot.obj`` (the
tutorial's teapot). Writes ``metrics.json`` (time per iteration, iterations to convergence,
final silhouette IoU, thresholded at 1/2, and rotation error) and ``fit.png`` (target,
start, result) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from ttp.data import bird_template
from ttp.geometry import (
    WeakPerspectiveCamera,
    geodesic_distance,
    load_mesh,
    normalize_verts,
    so3_exp,
)
from ttp.metrics import mask_iou
from ttp.models import atomic_save_figure, atomic_write_text, check_writable_directory
from ttp.render import soft_silhouette

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", type=Path, default=None, help="a mesh file (default: the bird)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "fit_camera")
    parser.add_argument("--size", type=int, default=256, help="image size in pixels")
    parser.add_argument("--sigma", type=float, default=1e-4, help="silhouette sharpness")
    parser.add_argument("--iterations", type=int, default=200, help="at most this many steps")
    parser.add_argument("--lr", type=float, default=0.05, help="Adam's learning rate")
    parser.add_argument("--coverage", type=float, default=0.3, help="target's image share")
    view = {"type": float, "nargs": 2, "metavar": ("AZIMUTH", "ELEVATION")}
    parser.add_argument("--target", default=(30.0, 50.0), help="target view, degrees", **view)
    parser.add_argument("--start", default=(0.0, 30.0), help="starting view, degrees", **view)
    parser.add_argument("--stop-iou", type=float, default=0.98, help="converged at this IoU")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    try:
        check_writable_directory(args.out)
    except OSError as error:
        parser.error(f"--out: {error}")
    return args


def load(mesh: Path | None) -> tuple[torch.Tensor, torch.Tensor, str]:
    if mesh is None:
        bird = bird_template(3)
        return bird.verts, bird.faces, "procedural bird (642 vertices, 1280 faces)"
    verts, faces = load_mesh(mesh)
    return normalize_verts(verts), faces, f"{mesh.name} ({len(verts)} vertices, {len(faces)} faces)"


def framing_scale(verts, faces, view, size, sigma, coverage) -> float:
    """The camera scale at which the silhouette from ``view`` covers ``coverage`` of the image
    (coverage grows with the scale squared, so one correction from scale 0.5 suffices)."""
    camera = WeakPerspectiveCamera.from_view(*view, scale=0.5)
    with torch.no_grad():
        share = float(soft_silhouette(camera.transform_points(verts), faces, size, sigma).mean())
    return 0.5 * (coverage / share) ** 0.5


def render(verts, faces, camera, size, sigma) -> torch.Tensor:
    return soft_silhouette(camera.transform_points(verts), faces, size, sigma)


def hard_iou(silhouette: torch.Tensor, target: torch.Tensor) -> float:
    """The IoU of the two silhouettes thresholded at 1/2 (the soft IoU of two equal soft
    silhouettes is below 1 wherever they are partial)."""
    return float(mask_iou((silhouette > 0.5).to(target.dtype), (target > 0.5).to(target.dtype)))


def fit(verts, faces, target, start, args):
    """Adam on the camera; returns the cameras and silhouettes of every step, and timings."""
    delta = torch.zeros(1, 3, requires_grad=True)  # rotation about the start, axis-angle
    translation = start.translation.clone().requires_grad_()
    log_scale = start.scale.log().clone().requires_grad_()
    optimizer = torch.optim.Adam([delta, translation, log_scale], lr=args.lr)

    def camera() -> WeakPerspectiveCamera:
        rotation = start.rotation @ so3_exp(delta)
        return WeakPerspectiveCamera(rotation, translation, log_scale.exp(), check=False)

    history, seconds = [], []
    bar = tqdm(range(args.iterations), desc="fit_camera", unit="it")
    for _ in bar:
        begin = time.perf_counter()
        optimizer.zero_grad()
        silhouette = render(verts, faces, camera(), args.size, args.sigma)
        loss = (silhouette - target).square().sum()
        iou = hard_iou(silhouette.detach(), target)
        history.append({"loss": float(loss.detach()), "iou": iou})
        bar.set_postfix(loss=f"{history[-1]['loss']:.1f}", iou=f"{iou:.3f}")
        if iou >= args.stop_iou:  # this camera is the result
            break
        loss.backward()
        optimizer.step()
        seconds.append(time.perf_counter() - begin)
    bar.close()
    return camera(), history, seconds


def figure(target, start, result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(9, 3.2))
    for ax, image, title in zip(axes, (target, start, result), ("target", "start", "result"),
                                strict=True):  # fmt: skip
        ax.imshow(image[0].detach().numpy(), cmap="gray", vmin=0, vmax=1)
        ax.set_title(title, fontsize=9)
        ax.set_axis_off()
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    verts, faces, name = load(args.mesh)
    scale = framing_scale(verts, faces, args.target, args.size, args.sigma, args.coverage)
    truth = WeakPerspectiveCamera.from_view(*args.target, scale=scale)
    start = WeakPerspectiveCamera.from_view(*args.start, scale=scale)
    with torch.no_grad():
        target = render(verts, faces, truth, args.size, args.sigma)
        start_silhouette = render(verts, faces, start, args.size, args.sigma)
    result, history, seconds = fit(verts, faces, target, start, args)
    with torch.no_grad():
        final = render(verts, faces, result, args.size, args.sigma)
        error = float(geodesic_distance(result.rotation, truth.rotation).rad2deg())
    converged = history[-1]["iou"] >= args.stop_iou
    steady = seconds[1:] or seconds or [0.0]  # the first step includes one-off allocation
    metrics = {
        "mesh": name,
        "image_size": args.size,
        "sigma": args.sigma,
        "coverage": float(target.mean()),
        "iterations": len(seconds),
        "converged": converged,
        "start_iou": hard_iou(start_silhouette, target),
        "final_iou": hard_iou(final, target),
        "rotation_error_deg": error,
        "seconds_per_iteration_median": sorted(steady)[len(steady) // 2],
        "seconds_total": sum(seconds),
        "threads": torch.get_num_threads(),
        "history": history,
    }
    atomic_write_text(json.dumps(metrics, indent=2), args.out / "metrics.json")
    figure(target, start_silhouette, final, args.out / "fit.png")
    print(
        f"{name}: {len(history)} iterations ({'converged' if converged else 'not converged'}), "
        f"IoU {metrics['start_iou']:.3f} -> {metrics['final_iou']:.3f}, rotation error "
        f"{error:.1f} deg, {1e3 * metrics['seconds_per_iteration_median']:.0f} ms per iteration "
        f"on {metrics['threads']} threads"
    )
    print(f"wrote {args.out / 'metrics.json'} and {args.out / 'fit.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
