r"""3D IoU of solid voxelisations: the PASCAL3D+ protocol of Tulsiani et al. and CMR.

The meshes are voxelised on the CPU with numpy, scipy and libigl (imported when called);
nothing here is differentiable.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ttp.geometry import check_tensor

__all__ = ["solid_voxels", "voxel_iou"]

#: points closer than this to a voxel face (in voxel units) lie on it and mark no voxel;
#: float64 coordinates carry a few ulps of error, far below sqrt(eps) ~ 1.5e-8
_ON_PLANE = float(np.sqrt(np.finfo(np.float64).eps))


def _check_mesh(verts: object, faces: object, names: tuple[str, str]) -> None:
    check_tensor(verts, names[0], (None, 3))
    check_tensor(faces, names[1], (None, 3), floating=False)
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= verts.shape[0]):
        raise ValueError(
            f"{names[1]}: expected vertex indices in [0, {verts.shape[0] - 1}] "
            f"(0-based), got [{int(faces.min())}, {int(faces.max())}]"
        )


def _bounding_cube(verts: np.ndarray) -> tuple[np.ndarray, float]:
    """The bounding box's centre and diagonal."""
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo))


def _surface_samples(verts: np.ndarray, faces: np.ndarray, spacing: float) -> np.ndarray:
    """(M, 3) points on every face, on a barycentric lattice finer than ``spacing``."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    longest = np.stack(
        [
            np.linalg.norm(b - a, axis=1),
            np.linalg.norm(c - b, axis=1),
            np.linalg.norm(a - c, axis=1),
        ]
    ).max(axis=0)
    steps = np.maximum(1, np.ceil(longest / spacing)).astype(np.int64)
    samples = []
    for n in np.unique(steps):
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        u, v = i[keep] / n, j[keep] / n  # (L,)
        sel = steps == n
        points = (
            a[sel, None] * (1.0 - u - v)[None, :, None]
            + b[sel, None] * u[None, :, None]
            + c[sel, None] * v[None, :, None]
        )
        samples.append(points.reshape(-1, 3))
    return np.concatenate(samples) if samples else np.zeros((0, 3))


def _voxelize(
    verts: np.ndarray, faces: np.ndarray, resolution: int, center: np.ndarray, size: float
) -> np.ndarray:
    """(R, R, R) bool occupancy of the cube of side ``size`` centred at ``center``."""
    import igl
    from scipy import ndimage

    grid = np.zeros((resolution,) * 3, dtype=bool)
    if faces.shape[0] == 0:
        return grid
    pitch = size / resolution
    lo = center - size / 2.0
    # surface: every voxel whose open interior holds a surface point
    q = (_surface_samples(verts, faces, pitch / 2.0) - lo) / pitch  # voxel units
    inside = ((q >= 0) & (q < resolution)).all(axis=1)
    on_plane = (np.abs(q - np.round(q)) <= _ON_PLANE).any(axis=1)
    idx = np.floor(q[inside & ~on_plane]).astype(np.int64)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    # interior: voxel centres with |winding number| >= 1/2 (either orientation)
    first = np.clip(np.floor((verts.min(axis=0) - lo) / pitch).astype(np.int64), 0, resolution)
    last = np.clip(np.ceil((verts.max(axis=0) - lo) / pitch).astype(np.int64), 0, resolution)
    if (last > first).all():
        axes = [np.arange(first[k], last[k]) for k in range(3)]
        ijk = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        centres = lo + (ijk + 0.5) * pitch
        winding = igl.fast_winding_number(
            np.ascontiguousarray(verts), np.ascontiguousarray(faces), centres
        )
        solid = ijk[np.abs(winding) >= 0.5]
        grid[solid[:, 0], solid[:, 1], solid[:, 2]] = True
    # and whatever the shell encloses (open or inconsistently oriented CAD meshes)
    return ndimage.binary_fill_holes(grid)


def _resolution(resolution: object) -> int:
    if not isinstance(resolution, int) or isinstance(resolution, bool) or resolution < 1:
        raise ValueError(f"resolution: expected a positive int, got {resolution!r}")
    return resolution


def _numpy(verts: torch.Tensor, faces: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    return (
        verts.detach().to("cpu", torch.float64).numpy(),
        faces.detach().to("cpu", torch.int64).numpy(),
    )


def solid_voxels(
    verts: torch.Tensor,
    faces: torch.Tensor,
    resolution: int = 32,
    center: Sequence[float] | torch.Tensor | None = None,
    size: float | None = None,
) -> torch.Tensor:
    r"""The solid (filled) occupancy of a triangle mesh on a cubic grid of ``resolution`` per side.

    The grid is the axis-aligned cube of side ``size`` centred at ``center``, split into
    voxels of pitch :math:`h = \text{size} / R`; voxel :math:`(i, j, k)` covers
    :math:`[\,c - \text{size}/2 + (i, j, k)\,h,\; c - \text{size}/2 + (i + 1, j + 1, k + 1)\,h)`.
    A voxel is occupied when

    - the surface passes through its open interior (tested on points sampled on every face
      on a barycentric lattice finer than :math:`h/2`, the density of trimesh's
      ``voxelize_subdivide``; a face lying exactly on a voxel face marks neither side), or
    - its centre is inside the mesh, :math:`|w| \ge 1/2` for the generalised winding number
      :math:`w` (libigl's ``fast_winding_number``; robust to holes, and either orientation
      counts, since CAD models are often inconsistently oriented), or
    - it is enclosed by occupied voxels (``scipy.ndimage.binary_fill_holes``), which fills
      open shells whose winding number fails.

    Args:
        verts: (N, 3) vertex positions.
        faces: (F, 3) int64 vertex indices (0-based).
        resolution: the number R of voxels along each axis.
        center: the grid's centre (3 floats or a (3,) tensor); default the centre of the
            mesh's bounding box.
        size: the grid's side; default the diagonal of the mesh's bounding box (the
            PASCAL3D+ normalisation, see :func:`voxel_iou`).

    Returns:
        (R, R, R) bool occupancy, indexed ``[x, y, z]``, on the device of ``verts``.

    Raises:
        TypeError: wrong types or dtypes.
        ShapeError: wrong shapes.
        ValueError: face indices out of range, a non-positive resolution or size, or a
            default size of 0 (all vertices equal).

    Note:
        Not differentiable (computed with numpy on the CPU). A mesh without faces has no
        voxels. Thin parts (thinner than a voxel) are kept by the surface test; a face that
        only clips a voxel's corner between two samples can be missed.

    Example:
        >>> verts = torch.tensor([[x, y, z] for x in (0.0, 1) for y in (0.0, 1) for z in (0.0, 1)])
        >>> faces = torch.tensor([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5],
        ...                       [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
        ...                       [1, 5, 7], [1, 7, 3]])
        >>> solid_voxels(verts, faces, resolution=4, center=(1.0, 1.0, 1.0), size=2.0).sum()
        tensor(8)
    """
    _check_mesh(verts, faces, ("verts", "faces"))
    resolution = _resolution(resolution)
    v, f = _numpy(verts, faces)
    if verts.shape[0] == 0:
        raise ValueError("verts: expected at least one vertex, got none")
    box_center, diagonal = _bounding_cube(v)
    if center is None:
        c = box_center
    else:
        c = np.asarray(
            center.detach().cpu() if isinstance(center, torch.Tensor) else center, np.float64
        )
        if c.shape != (3,):
            raise ValueError(f"center: expected 3 coordinates, got shape {c.shape}")
    if size is None:
        if diagonal <= 0:
            raise ValueError("verts: the bounding box is a point; pass size explicitly")
        size = diagonal
    elif not float(size) > 0:
        raise ValueError(f"size: expected a positive float, got {size!r}")
    grid = _voxelize(v, f, resolution, c, float(size))
    return torch.from_numpy(grid).to(verts.device)


def _iou(
    verts_pred: torch.Tensor,
    faces_pred: torch.Tensor,
    verts_gt: torch.Tensor,
    faces_gt: torch.Tensor,
    resolution: int,
) -> float:
    vp, fp = _numpy(verts_pred, faces_pred)
    vg, fg = _numpy(verts_gt, faces_gt)
    if vg.shape[0] == 0:
        raise ValueError("verts_gt: expected at least one vertex, got none")
    center, size = _bounding_cube(vg)
    if size <= 0:
        raise ValueError("verts_gt: the ground-truth bounding box is a point; IoU is undefined")
    pred = _voxelize(vp, fp, resolution, center, size)
    gt = _voxelize(vg, fg, resolution, center, size)
    union = np.count_nonzero(pred | gt)
    return 1.0 if union == 0 else np.count_nonzero(pred & gt) / union


def voxel_iou(
    verts_pred: torch.Tensor | Sequence[torch.Tensor],
    faces_pred: torch.Tensor | Sequence[torch.Tensor],
    verts_gt: torch.Tensor | Sequence[torch.Tensor],
    faces_gt: torch.Tensor | Sequence[torch.Tensor],
    resolution: int = 32,
) -> torch.Tensor:
    r"""3D IoU of a predicted and a ground-truth mesh, voxelised solid on the GT's grid.

    The PASCAL3D+ protocol of Tulsiani et al. (*Multi-view Supervision for Single-view
    Reconstruction via Differentiable Ray Consistency*, CVPR 2017; their
    ``precomputeVoxelsP3d.m`` and ``iouBenchmark.m``), used by CMR (Kanazawa et al., ECCV 2018)
    for its PASCAL3D+ numbers. Both meshes are in the same canonical frame; one translation and
    scale, computed **from the ground truth alone**, map the cube

    .. math::
        \Big[c - \tfrac{\ell}{2},\; c + \tfrac{\ell}{2}\Big]^3,\qquad
        c = \tfrac{1}{2}(\min_i y_i + \max_i y_i),\quad \ell = \| \max_i y_i - \min_i y_i \|

    (the centre :math:`c` and the diagonal :math:`\ell` of the GT's bounding box) onto a
    ``resolution``\ :sup:`3` grid (32 in the protocol). PASCAL3D+ CAD models are normalised to
    a centred bounding box of diagonal 1, so on them this is exactly the fixed
    :math:`[-\tfrac12, \tfrac12]^3` grid of Tulsiani et al.; elsewhere it is the same
    normalisation. Both meshes are voxelised solid on that grid (:func:`solid_voxels`:
    occupancy = surface, winding number :math:`\ge 1/2`, or enclosed), and

    .. math::
        \operatorname{IoU} = \frac{|P \cap G|}{|P \cup G|} .

    The grid depends on the ground truth only, so the GT voxels can be cached and
    predictions are judged in a fixed frame. The choice has a cost, stated here: the
    cube reaches :math:`(\ell - \text{extent})/2` beyond the GT's box along each axis, and a
    prediction's volume outside the cube is not counted (a gross over-size prediction is
    penalised only for its part inside). A grid fitted to both meshes jointly would count it,
    but makes the GT voxels depend on the prediction and is not the published protocol.
    Tulsiani et al. voxelise predictions that are already occupancy probabilities and
    threshold them; for meshes the occupancy is binary and the 0.5 threshold is the
    winding-number test.

    Args:
        verts_pred: (N, 3) predicted vertices, or a list of B such tensors.
        faces_pred: (F, 3) int64 faces of the prediction (0-based), or a list of B.
        verts_gt: (M, 3) ground-truth vertices, or a list of B.
        faces_gt: (G, 3) int64 faces of the ground truth (0-based; PASCAL3D+'s ``faces``
            are 1-based, subtract 1), or a list of B.
        resolution: voxels along each axis of the grid.

    Returns:
        () the IoU for single meshes, or (B,) one IoU per pair for lists; the dtype and
        device of (the first) ``verts_pred``.

    Raises:
        TypeError: wrong types or dtypes; a mix of single meshes and lists.
        ShapeError: wrong shapes.
        ValueError: face indices out of range, lists of different lengths or empty, a
            non-positive resolution, or a GT whose bounding box is a point.

    Note:
        Two meshes with no voxels at all have IoU 1 (only possible for a GT without faces).
        Not differentiable: it is an evaluation protocol, computed with numpy on the CPU.

    Example:
        >>> verts = torch.tensor([[x, y, z] for x in (0.0, 1) for y in (0.0, 1) for z in (0.0, 1)])
        >>> faces = torch.tensor([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5],
        ...                       [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
        ...                       [1, 5, 7], [1, 7, 3]])
        >>> half = verts * torch.tensor([1.0, 1.0, 0.5]) # the bottom half of the cube
        >>> voxel_iou(half, faces, verts, faces, resolution=16)
        tensor(0.5000)
    """
    resolution = _resolution(resolution)
    args = (verts_pred, faces_pred, verts_gt, faces_gt)
    names = ("verts_pred", "faces_pred", "verts_gt", "faces_gt")
    single = [isinstance(a, torch.Tensor) for a in args]
    if all(single):
        _check_mesh(verts_pred, faces_pred, names[:2])
        _check_mesh(verts_gt, faces_gt, names[2:])
        value = _iou(verts_pred, faces_pred, verts_gt, faces_gt, resolution)
        return torch.tensor(value, dtype=verts_pred.dtype, device=verts_pred.device)
    if any(single):
        raise TypeError(
            "verts_pred, faces_pred, verts_gt, faces_gt: expected four tensors or four lists "
            f"of tensors, got {', '.join(type(a).__name__ for a in args)}"
        )
    for arg, name in zip(args, names, strict=True):
        if not isinstance(arg, (list, tuple)):
            raise TypeError(
                f"{name}: expected a tensor or a list of tensors, got {type(arg).__name__}"
            )
    count = len(verts_pred)
    if count == 0:
        raise ValueError("verts_pred: expected at least one mesh, got an empty list")
    for arg, name in zip(args[1:], names[1:], strict=True):
        if len(arg) != count:
            raise ValueError(f"{name}: expected {count} meshes like verts_pred, got {len(arg)}")
    values = []
    for b in range(count):
        item = [f"{name}[{b}]" for name in names]
        _check_mesh(verts_pred[b], faces_pred[b], (item[0], item[1]))
        _check_mesh(verts_gt[b], faces_gt[b], (item[2], item[3]))
        values.append(_iou(verts_pred[b], faces_pred[b], verts_gt[b], faces_gt[b], resolution))
    return torch.tensor(values, dtype=verts_pred[0].dtype, device=verts_pred[0].device)
