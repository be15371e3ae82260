"""Tests for ``ttp.metrics.voxel``: solid voxelisation and the PASCAL3D+ 3D IoU.

References: hand-counted voxels of boxes placed on the grid, trimesh's ``voxelized(pitch).fill()``
(a differently aligned grid, so only the volumes are compared, loosely), a per-pair loop, and the
PASCAL3D+ aeroplane CAD models (unit-diagonal, centred: the protocol's grid is the fixed
[-1/2, 1/2]^3 cube on them).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
import trimesh

from ttp.geometry import ShapeError
from ttp.metrics import solid_voxels, voxel_iou

F64 = torch.float64

#: the 12 outward triangles of the box with corners index (x, y, z) -> 4x + 2y + z
BOX_FACES = torch.tensor(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
)  # fmt: skip


def box(lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0), dtype=F64) -> torch.Tensor:
    """(8, 3) corners of an axis-aligned box, in BOX_FACES order."""
    corners = [
        [(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    ]
    return torch.tensor(corners, dtype=dtype)


@functools.cache
def load_aeroplanes(path: Path) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
    """The PASCAL3D+ aeroplane CAD models as (verts, faces) with faces still 1-based."""
    data = scipy.io.loadmat(path, struct_as_record=False, squeeze_me=True)
    return tuple(
        (
            torch.from_numpy(m.vertices.astype(np.float64)),
            torch.from_numpy(m.faces.astype(np.int64)),
        )
        for m in data["aeroplane"]
    )


@pytest.fixture
def aeroplanes(shared_data: Path) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
    return load_aeroplanes(shared_data / "pascal3d" / "aeroplane.mat")


# ----------------------------------------------------------------------------------------------
# solid_voxels
# ----------------------------------------------------------------------------------------------


def test_box_filling_the_grid():
    """Faces on the grid's boundary mark nothing; every centre is inside."""
    grid = solid_voxels(box(), BOX_FACES, resolution=8, center=(0.5, 0.5, 0.5), size=1.0)
    assert grid.shape == (8, 8, 8) and grid.dtype == torch.bool and grid.all()


def test_box_in_one_octant():
    grid = solid_voxels(box(), BOX_FACES, resolution=32, center=(1.0, 1.0, 1.0), size=2.0)
    assert int(grid.sum()) == 16**3 and grid[:16, :16, :16].all()


def test_thin_plate_keeps_one_layer():
    """A plate thinner than a voxel holds no voxel centre; the surface test keeps it."""
    plate = box(hi=(1.0, 1.0, 0.01), lo=(0.0, 0.0, 0.005))
    grid = solid_voxels(plate, BOX_FACES, resolution=32, center=(0.5, 0.5, 0.5), size=1.0)
    assert int(grid.sum()) == 32 * 32 and grid[:, :, 0].all()


def test_orientation_does_not_matter():
    """Inward faces (winding number -1) and mixed orientations give the same solid."""
    kwargs = {"resolution": 16, "center": (0.4, 0.5, 0.6), "size": 1.7}
    reference = solid_voxels(box(), BOX_FACES, **kwargs)
    assert reference.sum() > 0
    assert torch.equal(solid_voxels(box(), BOX_FACES.flip(1), **kwargs), reference)
    mixed = BOX_FACES.clone()
    mixed[::2] = mixed[::2].flip(1)
    assert torch.equal(solid_voxels(box(), mixed, **kwargs), reference)


def test_default_grid_is_the_bounding_box_diagonal():
    verts = box(hi=(2.0, 1.0, 0.5))
    default = solid_voxels(verts, BOX_FACES, resolution=16)
    explicit = solid_voxels(
        verts, BOX_FACES, resolution=16, center=torch.tensor([1.0, 0.5, 0.25]), size=math.sqrt(5.25)
    )
    assert torch.equal(default, explicit)


def test_no_faces_no_voxels():
    grid = solid_voxels(box(), torch.zeros(0, 3, dtype=torch.int64), resolution=4)
    assert grid.shape == (4, 4, 4) and not grid.any()


def test_solid_voxels_errors():
    with pytest.raises(ValueError, match=r"faces: expected vertex indices in \[0, 7\] \(0-based\)"):
        solid_voxels(box(), BOX_FACES + 1)
    with pytest.raises(TypeError, match="faces: expected an integer tensor"):
        solid_voxels(box(), BOX_FACES.double())
    with pytest.raises(ShapeError, match=r"verts: expected shape \(\*, 3\)"):
        solid_voxels(box()[:, :2], BOX_FACES)
    with pytest.raises(ValueError, match="resolution: expected a positive int, got 0"):
        solid_voxels(box(), BOX_FACES, resolution=0)
    with pytest.raises(ValueError, match=r"size: expected a positive float, got 0\.0"):
        solid_voxels(box(), BOX_FACES, size=0.0)
    with pytest.raises(ValueError, match="center: expected 3 coordinates"):
        solid_voxels(box(), BOX_FACES, center=(0.0, 0.0))
    with pytest.raises(ValueError, match="verts: the bounding box is a point"):
        solid_voxels(torch.zeros(3, 3), torch.tensor([[0, 1, 2]]))


# ----------------------------------------------------------------------------------------------
# voxel_iou: hand-made cases
# ----------------------------------------------------------------------------------------------


def test_mesh_against_itself_is_one(dtype):
    iou = voxel_iou(box(dtype=dtype), BOX_FACES, box(dtype=dtype), BOX_FACES)
    assert iou.shape == () and iou.dtype == dtype and iou.item() == 1.0


def test_cube_against_half_cube_is_one_half():
    """The GT grid is centred on the cube, so the half-cube's top is a voxel face."""
    half = box(hi=(1.0, 1.0, 0.5))
    assert voxel_iou(half, BOX_FACES, box(), BOX_FACES).item() == 0.5
    # the grid follows the ground truth: on the half-cube's grid (side 1.5, pitch 3/64, from
    # z = -1/2) the half-cube spans z-layers 10..21 (12) and the cube 10..31 (22)
    assert voxel_iou(box(), BOX_FACES, half, BOX_FACES).item() == pytest.approx(12 / 22)


def test_translated_copy_by_whole_voxels():
    """The unit cube spans 20 layers of the grid (pitch sqrt(3)/32, layers 6..25 along x);
    shifted 4 voxels it shares 16 of 24 layers."""
    pitch = math.sqrt(3.0) / 32
    shifted = box() + torch.tensor([4 * pitch, 0.0, 0.0], dtype=F64)
    assert voxel_iou(shifted, BOX_FACES, box(), BOX_FACES).item() == pytest.approx(16 / 24)


def test_prediction_outside_the_grid_is_not_counted():
    """Shifted 12 voxels, the copy spans layers 18..37; 32..37 fall off the GT's grid, so the
    union is layers 6..31 (26), not 6..37 (32)."""
    pitch = math.sqrt(3.0) / 32
    shifted = box() + torch.tensor([12 * pitch, 0.0, 0.0], dtype=F64)
    assert voxel_iou(shifted, BOX_FACES, box(), BOX_FACES).item() == pytest.approx(8 / 26)


def test_disjoint_is_zero_and_scale_invariant():
    far = box() + 10.0
    assert voxel_iou(far, BOX_FACES, box(), BOX_FACES).item() == 0.0
    half = box(hi=(1.0, 1.0, 0.5))
    assert voxel_iou(7.0 * half, BOX_FACES, 7.0 * box(), BOX_FACES).item() == 0.5


def test_lists_equal_looped():
    pitch = math.sqrt(3.0) / 32
    preds = [box(), box(hi=(1.0, 1.0, 0.5)), box() + torch.tensor([4 * pitch, 0, 0], dtype=F64)]
    gts = [box(), box(), box()]
    faces = [BOX_FACES] * 3
    batched = voxel_iou(preds, faces, gts, faces)
    assert batched.shape == (3,) and batched.dtype == F64
    looped = torch.stack(
        [voxel_iou(p, BOX_FACES, g, BOX_FACES) for p, g in zip(preds, gts, strict=True)]
    )
    torch.testing.assert_close(batched, looped)
    torch.testing.assert_close(batched, torch.tensor([1.0, 0.5, 2 / 3], dtype=F64))
    assert voxel_iou(tuple(preds), tuple(faces), tuple(gts), tuple(faces)).shape == (3,)


def test_voxel_iou_errors():
    faces = BOX_FACES
    with pytest.raises(TypeError, match="expected four tensors or four lists of tensors"):
        voxel_iou(box(), faces, [box()], [faces])
    with pytest.raises(ValueError, match="faces_gt: expected 2 meshes like verts_pred, got 1"):
        voxel_iou([box(), box()], [faces, faces], [box(), box()], [faces])
    with pytest.raises(ValueError, match="verts_pred: expected at least one mesh"):
        voxel_iou([], [], [], [])
    with pytest.raises(
        TypeError, match="verts_gt: expected a tensor or a list of tensors, got dict"
    ):
        voxel_iou([box()], [faces], {}, [faces])
    with pytest.raises(ShapeError, match=r"verts_gt\[1\]: expected shape \(\*, 3\)"):
        voxel_iou([box(), box()], [faces, faces], [box(), box()[:, :2]], [faces, faces])
    with pytest.raises(ValueError, match=r"faces_pred: expected vertex indices in \[0, 7\]"):
        voxel_iou(box(), faces + 1, box(), faces)
    with pytest.raises(ValueError, match="verts_gt: the ground-truth bounding box is a point"):
        voxel_iou(box(), faces, torch.zeros(3, 3, dtype=F64), torch.tensor([[0, 1, 2]]))
    with pytest.raises(ValueError, match=r"resolution: expected a positive int, got 2\.5"):
        voxel_iou(box(), faces, box(), faces, resolution=2.5)


# ----------------------------------------------------------------------------------------------
# PASCAL3D+ aeroplanes
# ----------------------------------------------------------------------------------------------


def test_aeroplane_against_itself(aeroplanes):
    verts, faces = aeroplanes[4]
    assert voxel_iou(verts, faces - 1, verts, faces - 1).item() == 1.0


def test_aeroplane_one_based_faces_are_rejected(aeroplanes):
    verts, faces = aeroplanes[0]  # uses its last vertex
    with pytest.raises(ValueError, match=r"faces_gt: expected vertex indices in \[0, 27391\]"):
        voxel_iou(verts, faces - 1, verts, faces)


def test_two_aeroplanes_overlap_partly(aeroplanes):
    (v2, f2), (v4, f4), (v5, f5) = aeroplanes[2], aeroplanes[4], aeroplanes[5]
    iou = voxel_iou([v4, v2], [f4 - 1, f2 - 1], [v5, v4], [f5 - 1, f4 - 1])
    assert ((iou > 0.1) & (iou < 0.9)).all(), iou
    # unit-diagonal, centred models share one grid, so the IoU is symmetric on them
    assert voxel_iou(v4, f4 - 1, v2, f2 - 1).item() == iou[1].item()


def test_aeroplane_grid_is_the_unit_cube_and_volume_matches_trimesh(aeroplanes):
    verts, faces = aeroplanes[5]
    ours = solid_voxels(verts, faces - 1)
    fixed = solid_voxels(verts, faces - 1, center=(0.0, 0.0, 0.0), size=1.0)
    assert torch.equal(ours, fixed)
    mesh = trimesh.Trimesh(verts.numpy(), (faces - 1).numpy(), process=False)
    reference = int(mesh.voxelized(1.0 / 32).fill().matrix.sum())
    assert abs(int(ours.sum()) - reference) < 0.25 * reference
