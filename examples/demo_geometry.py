"""A tour of ``ttp.geometry`` on data the project makes itself (no downloads, no ../shared).

It builds a 642-vertex sphere template (the size of TTP's bird template) and a bird-like
deformation of it, normalises it, subdivides it once with Loop's scheme, views it through
random weak-perspective cameras and their mirrors, checks the SO(3) maps at the hard angles,
and writes a report and a figure to ``--out``. (The README's main job is
``examples/reproduce_ttp.py``.)

Run: ``python examples/demo_geometry.py --out results/demo_geometry``
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from ttp.geometry import (
    WeakPerspectiveCamera,
    geodesic_distance,
    loop_subdivide,
    mesh_edges,
    normalize_verts,
    random_rotation,
    so3_exp,
    so3_log,
    vertex_normals,
)
from ttp.models import atomic_save_figure, atomic_write_text, check_writable_directory


def sphere_template() -> tuple[torch.Tensor, torch.Tensor]:
    """A level-3 icosphere (642 vertices, 1280 faces) stretched into a bird-like body."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3)
    verts = torch.as_tensor(sphere.vertices, dtype=torch.float64)
    faces = torch.as_tensor(sphere.faces, dtype=torch.int64)
    x, y, z = verts.unbind(-1)
    body = torch.stack((0.6 * x, 1.2 * y + 0.25 * torch.exp(-8 * (y + 0.8) ** 2), 0.7 * z), -1)
    return normalize_verts(body), faces


def so3_report(dtype: torch.dtype) -> dict[str, float]:
    """Worst exp/log round-trip error and gradient norm at the hard angles."""
    angles = [0.0, 1e-8, 1e-4, 0.5, math.pi / 2, math.pi - 1e-6]
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=dtype), dim=0)
    w = (torch.tensor(angles, dtype=dtype)[:, None] * axis).requires_grad_(True)
    back = so3_log(so3_exp(w))
    back.sum().backward()
    return {
        "max_roundtrip_error": float((back - w).detach().abs().max()),
        "gradients_finite": bool(torch.isfinite(w.grad).all()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/demo_geometry"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=8)
    args = parser.parse_args()
    try:
        check_writable_directory(args.out)
    except OSError as error:
        parser.error(f"--out: {error}")
    start = time.perf_counter()
    g = torch.Generator().manual_seed(args.seed)

    verts, faces = sphere_template()
    sub = loop_subdivide(verts, faces)
    normals = vertex_normals(verts, faces)
    outward = float((normals * verts).sum(-1).gt(0).double().mean())

    rotation = random_rotation(args.views, generator=g, dtype=torch.float64)
    translation = 0.1 * torch.randn(args.views, 2, generator=g, dtype=torch.float64)
    scale = 0.5 + 0.1 * torch.rand(args.views, generator=g, dtype=torch.float64)
    camera = WeakPerspectiveCamera(rotation, translation, scale)
    points = verts.expand(args.views, -1, -1)
    image = camera.project(points)
    flip = verts.new_tensor([-1.0, 1.0, 1.0])
    mirrored = camera.mirror().project(points * flip)
    mirror_error = float((mirrored - image * flip[:2]).abs().max())
    packed_error = float(
        geodesic_distance(
            WeakPerspectiveCamera.from_packed(camera.to_packed()).rotation, rotation
        ).max()
    )

    report = {
        "template": {
            "verts": verts.shape[0],
            "faces": faces.shape[0],
            "edges": mesh_edges(faces).shape[0],
            "rms_radius": float(verts.pow(2).sum(-1).mean().sqrt()),
            "outward_normals_fraction": outward,
        },
        "loop_subdivision": {"verts": sub.verts.shape[0], "faces": sub.faces.shape[0]},
        "camera": {
            "views": args.views,
            "mirror_max_error": mirror_error,
            "packed_roundtrip_max_angle": packed_error,
        },
        "so3": {
            str(dt).replace("torch.", ""): so3_report(dt) for dt in (torch.float32, torch.float64)
        },
        "seconds": round(time.perf_counter() - start, 3),
    }
    atomic_write_text(json.dumps(report, indent=2), args.out / "report.json")
    _figure(image, mirrored, args.out / "views.png")
    print(json.dumps(report, indent=2))
    print(f"wrote {args.out / 'report.json'} and {args.out / 'views.png'}")


def _figure(image: torch.Tensor, mirrored: torch.Tensor, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = min(4, image.shape[0])
    fig, axes = plt.subplots(2, views, figsize=(3 * views, 6), squeeze=False)
    for i in range(views):
        for row, (pts, title) in enumerate(((image, "view"), (mirrored, "mirrored"))):
            ax = axes[row, i]
            ax.scatter(pts[i, :, 0], pts[i, :, 1], s=1)
            ax.set_xlim(-1, 1)
            ax.set_ylim(1, -1)  # NDC: y down
            ax.set_aspect("equal")
            ax.set_title(f"{title} {i}")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=80)
    plt.close(fig)


if __name__ == "__main__":
    main()
