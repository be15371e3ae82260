"""Tests for ``ttp.data.template``: the procedural bird, templates from file, symmetry, modes.

References: libigl's generalised winding number (a closed, outward, non-self-intersecting mesh
has winding number 0 just outside every face and 1 just inside), the Euler characteristic, a
least-squares fit of the infinitesimal rigid motions, and the README of the shared data (the
CUB flip permutation).
"""

from __future__ import annotations

import json

import igl
import numpy as np
import pytest
import torch

from ttp.data import (
    CategoryTemplate,
    bend_modes,
    bird_template,
    keypoint_flip_from_names,
    load_template,
    mirror_permutation,
    part_weights,
)
from ttp.data.bends import MODE_NAMES, PART_NAMES
from ttp.data.cub import CUB_KEYPOINT_FLIP, CUB_KEYPOINT_NAMES
from ttp.geometry import ShapeError, face_normals, mesh_edges

F64 = torch.float64
FLIP_X = torch.tensor([-1.0, 1.0, 1.0], dtype=F64)


@pytest.fixture(scope="module")
def bird() -> CategoryTemplate:
    return bird_template(dtype=F64)


@pytest.fixture(scope="module")
def cub_bird() -> CategoryTemplate:
    from builders import shared_data_dir

    root = shared_data_dir() / "templates"
    if not (root / "bird.obj").is_file():
        pytest.skip(f"bird template not found in {root} (set TTP_SHARED_DATA)")
    return load_template(root / "bird.obj", root / "bird_keypoints.json", dtype=F64)


def bad_faces(verts: torch.Tensor, faces: torch.Tensor) -> int:
    """Faces whose outside is not at winding number 0 or inside not at 1 (libigl)."""
    v, f = verts.numpy(), faces.numpy()
    centre = v[f].mean(1)
    normal = face_normals(verts, faces).numpy()
    outside = igl.winding_number(v, f, centre + 1e-5 * normal)
    inside = igl.winding_number(v, f, centre - 1e-5 * normal)
    return int((np.abs(outside) > 0.5).sum() + (np.abs(inside - 1) > 0.5).sum())


def rigid_residual(verts: torch.Tensor, field: torch.Tensor) -> float:
    """Relative residual of the best infinitesimal rigid motion t + w x X fitting ``field``."""
    n = verts.shape[0]
    x, y, z = verts.unbind(-1)
    zero, one = torch.zeros(n, dtype=F64), torch.ones(n, dtype=F64)
    # columns: translations, then w x X for the unit axes
    basis = torch.stack(
        [
            torch.stack((one, zero, zero), -1),
            torch.stack((zero, one, zero), -1),
            torch.stack((zero, zero, one), -1),
            torch.stack((zero, -z, y), -1),
            torch.stack((z, zero, -x), -1),
            torch.stack((-y, x, zero), -1),
        ],
        -1,
    ).reshape(3 * n, 6)
    target = field.reshape(3 * n)
    coef = torch.linalg.lstsq(basis, target[:, None]).solution
    return float((basis @ coef - target[:, None]).norm() / target.norm())


def dirichlet_ratio(field: torch.Tensor, edges: torch.Tensor) -> float:
    """Edge differences of a per-vertex field relative to its size (0 for a constant)."""
    diff = field[edges[:, 0]] - field[edges[:, 1]]
    centred = field - field.mean(0)
    return float((diff**2).sum() / (centred**2).sum())


# ---------------------------------------------------------------------------------------------
# the procedural bird


def test_bird_template_mesh(bird):
    assert bird.verts.shape == (642, 3) and bird.verts.dtype == F64
    assert bird.faces.shape == (1280, 3) and bird.faces.dtype == torch.int64
    edges = mesh_edges(bird.faces)
    assert bird.num_verts - edges.shape[0] + bird.faces.shape[0] == 2  # genus 0
    # watertight: every edge in exactly two faces
    directed = torch.stack((bird.faces, bird.faces.roll(-1, 1)), -1).reshape(-1, 2)
    counts = torch.unique(directed.sort(1).values, dim=0, return_counts=True)[1]
    assert bool((counts == 2).all())
    # outward and not self-intersecting
    assert bad_faces(bird.verts, bird.faces) == 0
    assert bird.name == "bird"


def test_bird_template_normalised(bird):
    assert torch.allclose(bird.verts.mean(0), torch.zeros(3, dtype=F64), atol=1e-12)
    assert bird.verts.pow(2).sum(-1).mean().sqrt().item() == pytest.approx(1.0, abs=1e-12)


def test_bird_template_is_bird_shaped(bird):
    v = bird.verts
    extent = v.amax(0) - v.amin(0)
    # long (beak to tail), wide (wings), flat
    assert extent[1] > extent[2] and extent[0] > extent[2]
    index = bird.keypoints.argmax(1)
    point = dict(zip(bird.keypoint_names, v[index], strict=True))
    assert int(index[1]) == int(v[:, 1].argmin())  # beak: the front tip
    assert int(index[13]) == int(v[:, 1].argmax())  # tail: the back tip
    assert point["crown"][2] > point["beak"][2] > point["belly"][2]
    assert point["left_wing"][0] == v[:, 0].max()
    for side in ("eye", "leg", "wing"):
        assert point[f"left_{side}"][0] > 0 > point[f"right_{side}"][0]


def test_bird_template_float32_default():
    template = bird_template()
    assert template.verts.dtype == torch.float32 and template.modes.dtype == torch.float32
    assert torch.allclose(template.verts.double(), bird_template(dtype=F64).verts, atol=1e-6)


def test_bird_template_subdivisions():
    template = bird_template(2)
    assert template.verts.shape == (162, 3) and template.modes.shape == (6, 162, 3)
    assert bad_faces(template.verts.double(), template.faces) == 0


@pytest.mark.parametrize("bad, error", [(0, ValueError), (6, ValueError), (2.0, TypeError)])
def test_bird_template_errors(bad, error):
    with pytest.raises(error, match="subdivisions"):
        bird_template(bad)


# ---------------------------------------------------------------------------------------------
# symmetry


def test_bird_mirror_is_an_exact_involution(bird):
    m = bird.mirror_index
    assert torch.equal(m[m], torch.arange(642))
    assert torch.equal(m.sort().values, torch.arange(642))
    assert (bird.mirror(bird.verts) - bird.verts).abs().max() < 1e-12
    assert torch.equal(mirror_permutation(bird.verts), m)


def test_bird_keypoint_flip_matches_the_mirror(bird):
    points = bird.keypoints @ bird.verts
    assert torch.allclose(points[bird.keypoint_flip], points * FLIP_X, atol=1e-12)
    assert bird.keypoint_names == CUB_KEYPOINT_NAMES
    assert tuple(bird.keypoint_flip.tolist()) == CUB_KEYPOINT_FLIP
    assert len(set(bird.keypoints.argmax(1).tolist())) == 15  # distinct vertices


def test_mirror_of_a_vertex_batch(bird, generator):
    verts = bird.verts + 0.1 * torch.randn(2, 3, 642, 3, generator=generator, dtype=F64)
    mirrored = bird.mirror(verts)
    assert mirrored.shape == verts.shape
    assert torch.allclose(bird.mirror(mirrored), verts)


def test_mirror_permutation_docstring_example():
    verts = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.1, 0.0], [0.0, 1.0, 0.0]])
    assert mirror_permutation(verts).tolist() == [1, 0, 2]


def test_mirror_permutation_errors():
    with pytest.raises(ShapeError, match="verts"):
        mirror_permutation(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="verts"):
        mirror_permutation(torch.zeros(4, 3, dtype=torch.int64))


@pytest.mark.parametrize(
    "names, expected",
    [
        (["Beak", "LEye", "REye", "Tail"], (0, 2, 1, 3)),
        (["left eye", "nose", "right eye"], (2, 1, 0)),
        (["wing_l", "wing_r", "leg", "rump"], (1, 0, 2, 3)),
        (["leftWing", "rightWing"], (1, 0)),
    ],
)
def test_keypoint_flip_from_names(names, expected):
    assert keypoint_flip_from_names(names) == expected


def test_keypoint_flip_from_names_none():
    assert keypoint_flip_from_names(["beak", "tail", "leg"]) is None
    assert keypoint_flip_from_names(["LEye", "Beak"]) is None  # no partner


# ---------------------------------------------------------------------------------------------
# parts and modes


def test_part_weights(bird):
    w = bird.parts
    assert w.shape == (len(PART_NAMES), 642)
    assert bool((w >= 0).all())
    assert torch.allclose(w.sum(0), torch.ones(642, dtype=F64), atol=1e-12)
    assert torch.allclose(w[:, bird.mirror_index], w, atol=1e-12)  # symmetric
    assert torch.equal(part_weights(bird.verts), w)
    # the beak is head, the tail tip tail, the wing tip wing
    index = dict(zip(bird.keypoint_names, bird.keypoints.argmax(1).tolist(), strict=True))
    assert w[1, index["beak"]] == 1 and w[3, index["tail"]] == 1
    assert w[2, index["left_wing"]] == 1


def test_modes_shapes(bird):
    assert bird.modes.shape == (6, 642, 3) and bird.mode_names == MODE_NAMES
    assert torch.equal(bend_modes(bird.verts), bird.modes)


def test_modes_are_smooth_and_not_rigid(bird, generator):
    edges = mesh_edges(bird.faces)
    noise = torch.randn(642, 3, generator=generator, dtype=F64)
    rough = dirichlet_ratio(noise, edges)
    for name, mode in zip(bird.mode_names, bird.modes, strict=True):
        assert mode.norm() > 0.1, name
        assert dirichlet_ratio(mode, edges) < 0.2 * rough, name
        assert rigid_residual(bird.verts, mode) > 0.3, name


def test_modes_are_linearly_independent(bird):
    singular = torch.linalg.svdvals(bird.modes.reshape(6, -1))
    assert singular.min() / singular.max() > 0.05


def test_modes_mirror_symmetry(bird, generator):
    """The mirror image of a shape is the shape with the head turn negated."""
    coefficients = 2 * torch.rand(4, 6, generator=generator, dtype=F64) - 1
    sign = torch.ones(6, dtype=F64)
    sign[MODE_NAMES.index("head_turn")] = -1
    mirrored = bird.mirror(bird.deform(coefficients))
    assert torch.allclose(mirrored, bird.deform(coefficients * sign), atol=1e-12)


def test_deformed_birds_stay_valid(bird, generator):
    coefficients = torch.cat(
        (torch.full((1, 6), 2.0, dtype=F64), 4 * torch.rand(5, 6, generator=generator) - 2)
    ).to(F64)
    for verts in bird.deform(coefficients):
        assert bad_faces(verts, bird.faces) == 0


def test_deform(bird):
    c = torch.zeros(3, 6, dtype=torch.float32)
    c[1, 2] = 1.5
    out = bird.deform(c)
    assert out.shape == (3, 642, 3) and out.dtype == torch.float32
    assert torch.allclose(out[0], bird.verts.float())
    assert torch.allclose(out[1], (bird.verts + 1.5 * bird.modes[2]).float())
    with pytest.raises(ShapeError, match="coefficients"):
        bird.deform(torch.zeros(3, 5))


# ---------------------------------------------------------------------------------------------
# templates from file


def test_load_template_cub_bird(cub_bird):
    t = cub_bird
    assert t.verts.shape == (642, 3) and t.faces.shape == (1280, 3)
    assert t.name == "bird"
    assert torch.allclose(t.verts.mean(0), torch.zeros(3, dtype=F64), atol=1e-12)
    assert t.verts.pow(2).sum(-1).mean().sqrt().item() == pytest.approx(1.0)
    assert t.num_keypoints == 15 and t.keypoint_names[:3] == ("Back", "Beak", "Belly")
    # the flip from the L/R names is the README's permutation
    assert tuple(t.keypoint_flip.tolist()) == CUB_KEYPOINT_FLIP
    assert t.modes.shape == (6, 642, 3)
    assert bad_faces(t.verts, t.faces) == 0


def test_cub_bird_symmetry(cub_bird):
    """The CUB template is only roughly symmetric: the nearest mirrored vertex is at most 0.19
    (mean 0.05) away, in units of the RMS radius, and the map is not a permutation."""
    error = (cub_bird.mirror(cub_bird.verts) - cub_bird.verts).norm(dim=-1)
    assert error.max() < 0.19 and error.mean() < 0.05
    assert len(set(cub_bird.mirror_index.tolist())) < 642


def test_cub_bird_modes_smooth_and_not_rigid(cub_bird, generator):
    edges = mesh_edges(cub_bird.faces)
    rough = dirichlet_ratio(torch.randn(642, 3, generator=generator, dtype=F64), edges)
    for name, mode in zip(cub_bird.mode_names, cub_bird.modes, strict=True):
        assert dirichlet_ratio(mode, edges) < 0.2 * rough, name
        assert rigid_residual(cub_bird.verts, mode) > 0.3, name


def test_cub_parts_file_gives_the_flip(shared_data):
    lines = (shared_data / "cub" / "parts.txt").read_text().splitlines()
    names = [line.split(" ", 1)[1].strip() for line in lines if line.strip()]
    assert keypoint_flip_from_names(names) == CUB_KEYPOINT_FLIP


def _obj(path, verts, faces):
    with open(path, "w") as fh:
        fh.writelines(f"v {x} {y} {z}\n" for x, y, z in verts.tolist())
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces.tolist())


def test_load_template_flip_by_geometry_and_explicit(tmp_path, bird):
    mesh = tmp_path / "thing.obj"
    _obj(mesh, 3 * bird.verts + 1, bird.faces)
    index = bird.keypoints.argmax(1).tolist()
    names = ["a", "b", "c", "d", "e", "f", "g", "h", "i", "j", "k", "l", "m", "n", "o"]
    keypoints = tmp_path / "kp.json"
    keypoints.write_text(json.dumps(dict(zip(names, index, strict=True))))
    t = load_template(mesh, keypoints)
    assert t.name == "thing" and t.verts.dtype == torch.float32
    assert torch.allclose(t.verts.double(), bird.verts, atol=1e-5)
    assert tuple(t.keypoint_flip.tolist()) == CUB_KEYPOINT_FLIP  # nearest mirrored keypoint
    explicit = load_template(mesh, keypoints, keypoint_flip=range(15), name="x")
    assert explicit.keypoint_flip.tolist() == list(range(15)) and explicit.name == "x"
    bare = load_template(mesh)
    assert bare.num_keypoints == 0 and bare.keypoints.shape == (0, 642)


def test_load_template_errors(tmp_path, bird):
    mesh = tmp_path / "thing.obj"
    _obj(mesh, bird.verts, bird.faces)
    with pytest.raises(FileNotFoundError, match="path"):
        load_template(tmp_path / "missing.obj")
    with pytest.raises(FileNotFoundError, match="keypoints"):
        load_template(mesh, tmp_path / "missing.json")
    keypoints = tmp_path / "kp.json"
    keypoints.write_text(json.dumps({"LEye": 1, "REye": 2}))
    with pytest.raises(ValueError, match="keypoint_flip: expected 2 entries"):
        load_template(mesh, keypoints, keypoint_flip=[0])
    with pytest.raises(ValueError, match="keypoint_flip: expected a permutation"):
        load_template(mesh, keypoints, keypoint_flip=[0, 0])
    keypoints.write_text(json.dumps({"LEye": 1, "REye": 642}))
    with pytest.raises(ValueError, match="vertex_indices"):
        load_template(mesh, keypoints)


def test_category_template_checks(bird):
    fields = dict(
        verts=bird.verts,
        faces=bird.faces,
        mirror_index=bird.mirror_index,
        keypoint_names=bird.keypoint_names,
        keypoints=bird.keypoints,
        keypoint_flip=bird.keypoint_flip,
        modes=bird.modes,
        mode_names=bird.mode_names,
        parts=bird.parts,
    )
    CategoryTemplate(**fields)
    cases = [
        ({"verts": bird.verts[:, :2]}, ShapeError, "verts"),
        ({"mirror_index": bird.mirror_index[:-1]}, ShapeError, "mirror_index"),
        ({"mirror_index": bird.mirror_index + 1}, ValueError, "mirror_index"),
        ({"keypoints": bird.keypoints[:-1]}, ShapeError, "keypoints"),
        ({"keypoint_flip": bird.keypoint_flip.flip(0)[:-1]}, ShapeError, "keypoint_flip"),
        ({"keypoint_flip": torch.zeros(15, dtype=torch.int64)}, ValueError, "keypoint_flip"),
        ({"modes": bird.modes[:, :-1]}, ShapeError, "modes"),
        ({"mode_names": MODE_NAMES[:-1]}, ShapeError, "modes"),
        ({"parts": bird.parts[:3]}, ShapeError, "parts"),
        ({"modes": bird.modes.float()}, TypeError, "modes"),
        ({"faces": bird.faces.double()}, TypeError, "faces"),
    ]
    for change, error, match in cases:
        with pytest.raises(error, match=match):
            CategoryTemplate(**{**fields, **change})


def test_template_to(bird):
    t = bird.to(dtype=torch.float32)
    assert t.verts.dtype == torch.float32 and t.faces.dtype == torch.int64
    assert t.mirror_index.dtype == torch.int64 and t.keypoint_names == bird.keypoint_names
