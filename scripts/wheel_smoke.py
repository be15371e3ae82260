"""Smoke test of an installed ttp wheel, run from outside the source tree by
scripts/test_wheel.sh: every subpackage imports with the core dependencies only, a solve
recovers a known pose, a silhouette backpropagates, and a missing extra is named."""

import importlib
import subprocess
import sys
from pathlib import Path

import torch

import ttp

source_tree = Path(__file__).resolve().parents[1]
installed = Path(ttp.__file__).resolve()
if "--in-tree" not in sys.argv:  # (--in-tree: try the script itself in the source tree)
    assert source_tree not in installed.parents, f"ttp imported from the source tree: {installed}"
assert (installed.parent / "py.typed").is_file(), "py.typed missing from the wheel"
for name in ttp.SUBPACKAGES:
    importlib.import_module(f"ttp.{name}")
version = subprocess.run(
    [sys.executable, "-m", "ttp", "--version"], capture_output=True, text=True, check=True
).stdout.strip()
assert version == f"ttp {ttp.__version__}", version

from ttp.data import bird_template  # noqa: E402
from ttp.geometry import WeakPerspectiveCamera, geodesic_distance, random_rotation  # noqa: E402
from ttp.render import soft_silhouette  # noqa: E402
from ttp.solvers import PoseDeformSolver  # noqa: E402

template = bird_template(subdivisions=2)
g = torch.Generator().manual_seed(0)
rotation = random_rotation(4, generator=g)
coefficients = 0.3 * torch.randn(4, template.modes.shape[0], generator=g)
verts = template.verts + torch.einsum("bk,knd->bnd", coefficients, template.modes)
camera = WeakPerspectiveCamera(
    rotation, 0.1 * torch.randn(4, 2, generator=g), torch.full((4,), 0.8)
)
points = camera.project(verts)
out = PoseDeformSolver(gamma=1e-6)(points, template.verts, template.modes)
error = geodesic_distance(out.rotation, rotation).rad2deg().max().item()
assert bool(out.converged.all()) and error < 1e-2, (out.converged, error)

verts = verts.requires_grad_()
silhouette = soft_silhouette(camera.transform_points(verts), template.faces, 32)
silhouette.mean().backward()
assert torch.isfinite(verts.grad).all() and verts.grad.abs().sum() > 0

if importlib.util.find_spec("theseus") is None:
    try:
        PoseDeformSolver(backend="theseus")
    except ImportError as missing:
        assert "ttp[theseus]" in str(missing), missing
    else:
        raise AssertionError("backend='theseus' without theseus-ai did not raise")
print(
    f"ttp {ttp.__version__} wheel: imports, solves (max rotation error {error:.1e} deg), "
    "renders and names missing extras"
)
