"""Slow, obviously correct twins of ``ttp.render``, written from the documented contract only.

Everything here is numpy float64 with a Python loop over faces (each face tested against every
pixel centre at once), so it is slow and only for small meshes and images:

- :func:`rasterize_naive`: pixel centre ``((2 j + 1) / W - 1, (2 i + 1) / H - 1)``; a face covers
  it when all three barycentrics ``lambda_0 = (b - p) x (c - p) / A``, ``lambda_1 = (c - p) x
  (a - p) / A``, ``lambda_2 = (a - p) x (b - p) / A`` with ``A = (b - a) x (c - a)`` are >= 0
  (inside or on the boundary); depth ``sum lambda_i z_i``; the K nearest by depth, ties by face
  index; background face -1, barycentrics 0, depth inf; faces with ``A = 0`` or a non-finite
  vertex never cover; with ``cull_backfaces`` faces with ``A > 0`` (outward side away from the
  camera: x right, y down, camera along +z) are skipped.
- :func:`soft_silhouette_naive`: ``1 - prod_f (1 - sigmoid(-delta_f / sigma))`` over *all*
  renderable faces, ``delta_f`` the squared distance to the triangle's boundary, negative
  inside; also returns the bound on what leaving out faces below ``min_probability`` can change.
- :func:`vertex_visibility_naive`: the three documented z-buffer rules, vertex by vertex.
- :class:`RayCaster`: ``trimesh.ray.ray_triangle.RayMeshIntersector`` (no embree, and no rtree
  installed, so a brute-force numpy box tree stands in for the r-tree) for ground truth on real
  meshes: one ray per pixel centre along +z, and one ray per vertex towards the camera.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector


def _numpy(x: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``(H, W)`` NDC x and y of the pixel centres, ``grid_sample(align_corners=False)``."""
    xs = (2 * np.arange(width) + 1) / width - 1
    ys = (2 * np.arange(height) + 1) / height - 1
    return np.meshgrid(xs, ys)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _renderable(tri: np.ndarray, cull_backfaces: bool) -> tuple[bool, float]:
    """(does this face ever cover a pixel, twice its signed screen area)."""
    a, b, c = tri[0], tri[1], tri[2]
    if not np.isfinite(tri).all():
        return False, float("nan")
    area = _cross(b[0] - a[0], b[1] - a[1], c[0] - a[0], c[1] - a[1])
    if area == 0 or (cull_backfaces and area > 0):
        return False, area
    return True, area


def rasterize_naive(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int | tuple[int, int],
    faces_per_pixel: int = 1,
    cull_backfaces: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(face_index (B, H, W, K), barycentric (B, H, W, K, 3), depth (B, H, W, K))``."""
    height, width = (image_size, image_size) if isinstance(image_size, int) else image_size
    v_all = _numpy(verts)
    f_all = faces.cpu().numpy()
    batch, num_faces, k = v_all.shape[0], f_all.shape[0], faces_per_pixel
    px, py = pixel_grid(height, width)
    face_index = np.full((batch, height, width, k), -1, dtype=np.int64)
    bary_out = np.zeros((batch, height, width, k, 3))
    depth_out = np.full((batch, height, width, k), np.inf)
    for bi in range(batch):
        depths = np.full((num_faces, height, width), np.inf)
        barys = np.zeros((num_faces, height, width, 3))
        for fi in range(num_faces):
            tri = v_all[bi, f_all[fi]]
            ok, area = _renderable(tri, cull_backfaces)
            if not ok:
                continue
            a, b, c = tri[0], tri[1], tri[2]
            l0 = _cross(b[0] - px, b[1] - py, c[0] - px, c[1] - py) / area
            l1 = _cross(c[0] - px, c[1] - py, a[0] - px, a[1] - py) / area
            l2 = _cross(a[0] - px, a[1] - py, b[0] - px, b[1] - py) / area
            inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
            z = l0 * a[2] + l1 * b[2] + l2 * c[2]
            depths[fi][inside] = z[inside]
            barys[fi][inside] = np.stack((l0, l1, l2), -1)[inside]
        # per pixel: sort the covering faces by (depth, face index); inf depth = not covering
        index = np.broadcast_to(np.arange(num_faces)[:, None, None], depths.shape)
        order = np.lexsort((index, depths), axis=0)  # last key is the primary one
        for layer in range(min(k, num_faces)):
            fi = order[layer]  # (H, W)
            d = np.take_along_axis(depths, fi[None], 0)[0]
            hit = np.isfinite(d)
            face_index[bi, ..., layer] = np.where(hit, fi, -1)
            depth_out[bi, ..., layer] = d
            bary = np.take_along_axis(barys, fi[None, ..., None], 0)[0]
            bary_out[bi, ..., layer, :] = np.where(hit[..., None], bary, 0.0)
    return face_index, bary_out, depth_out


def point_triangle_signed_sq_distance(
    tri: np.ndarray, px: np.ndarray, py: np.ndarray
) -> np.ndarray:
    """Squared distance from points to the triangle's boundary, negative inside (float64)."""
    best = np.full(px.shape, np.inf)
    for i in range(3):
        a, b = tri[i, :2], tri[(i + 1) % 3, :2]
        e = b - a
        length2 = e @ e
        if length2 > 0:
            t = np.clip(((px - a[0]) * e[0] + (py - a[1]) * e[1]) / length2, 0, 1)
        else:
            t = np.zeros(px.shape)
        dx, dy = px - a[0] - t * e[0], py - a[1] - t * e[1]
        best = np.minimum(best, dx * dx + dy * dy)
    a, b, c = tri[0], tri[1], tri[2]
    area = _cross(b[0] - a[0], b[1] - a[1], c[0] - a[0], c[1] - a[1])
    l0 = _cross(b[0] - px, b[1] - py, c[0] - px, c[1] - py) / area
    l1 = _cross(c[0] - px, c[1] - py, a[0] - px, a[1] - py) / area
    l2 = _cross(a[0] - px, a[1] - py, b[0] - px, b[1] - py) / area
    inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    return np.where(inside, -best, best)


def soft_silhouette_naive(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int | tuple[int, int],
    sigma: float,
    min_probability: float = 1e-4,
    cull_backfaces: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """``(S (B, H, W), dropped (B, H, W))``: the silhouette over all faces, and the summed
    ``-log(1 - D_f)`` of the faces with ``D_f < min_probability`` at each pixel, which bounds
    ``|S - S_without_them|`` (``1 - e^{-x}`` is 1-Lipschitz for x >= 0)."""
    height, width = (image_size, image_size) if isinstance(image_size, int) else image_size
    v_all = _numpy(verts)
    f_all = faces.cpu().numpy()
    px, py = pixel_grid(height, width)
    sil = np.zeros((v_all.shape[0], height, width))
    dropped = np.zeros_like(sil)
    for bi in range(v_all.shape[0]):
        uncovered = np.ones((height, width))
        for fi in range(f_all.shape[0]):
            tri = v_all[bi, f_all[fi]]
            ok, _ = _renderable(tri, cull_backfaces)
            if not ok:
                continue
            delta = point_triangle_signed_sq_distance(tri, px, py)
            with np.errstate(over="ignore", divide="ignore"):
                prob = 1 / (1 + np.exp(delta / sigma))  # sigmoid(-delta / sigma)
                dropped[bi] += np.where(prob < min_probability, -np.log1p(-prob), 0.0)
            uncovered = uncovered * (1 - prob)
        sil[bi] = 1 - uncovered
    return sil, dropped


def vertex_visibility_naive(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int | tuple[int, int],
    depth_tolerance: float | None = None,
) -> np.ndarray:
    """``(B, N)`` bool by the documented rule, one vertex and one face at a time.

    A vertex with finite coordinates inside ``[-1, 1]^2`` is visible unless a face without it as
    a corner, of non-zero area, contains its ``(x, y)`` (edge functions, boundary included) at
    an interpolated depth ``< z - tolerance`` (default ``1e-3 * 2 / min(H, W)``).
    """
    height, width = (image_size, image_size) if isinstance(image_size, int) else image_size
    tol = 1e-3 * 2 / min(height, width) if depth_tolerance is None else depth_tolerance
    v_all = _numpy(verts)
    f_all = faces.cpu().numpy()
    out = np.zeros(v_all.shape[:2], dtype=bool)
    for bi in range(v_all.shape[0]):
        corners = v_all[bi][f_all]  # (F, 3, 3)
        for i, (x, y, z) in enumerate(v_all[bi]):
            if not np.isfinite([x, y, z]).all() or abs(x) > 1 or abs(y) > 1:
                continue
            hidden = False
            for fi, (a, b, c) in enumerate(corners):
                if i in f_all[fi] or not np.isfinite(corners[fi]).all():
                    continue
                area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
                if area == 0:
                    continue
                w = [
                    (q[0] - x) * (r[1] - y) - (q[1] - y) * (r[0] - x)
                    for q, r in ((b, c), (c, a), (a, b))
                ]
                if all(wi * np.sign(area) >= 0 for wi in w):
                    depth = (w[0] * a[2] + w[1] * b[2] + w[2] * c[2]) / area
                    hidden |= depth < z - tol
            out[bi, i] = not hidden
    return out


class _BoxTree:
    """The two members of ``rtree.Index`` that trimesh's ray_triangle uses, by brute force."""

    def __init__(self, triangles: np.ndarray) -> None:
        self.lo, self.hi = triangles.min(axis=1), triangles.max(axis=1)
        self.bounds = np.concatenate((self.lo.min(axis=0), self.hi.max(axis=0)))

    def intersection(self, box) -> np.ndarray:
        box = np.asarray(box)
        return np.flatnonzero((self.lo <= box[3:]).all(1) & (self.hi >= box[:3]).all(1))


class _TriangleSoup:
    """What ``RayMeshIntersector`` reads from a mesh: triangles, their normals and a box tree."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray) -> None:
        mesh = trimesh.Trimesh(verts, faces, process=False)
        self.triangles = mesh.triangles
        self.face_normals = mesh.face_normals
        self.triangles_tree = _BoxTree(self.triangles)


class RayCaster:
    """Ray casting ground truth for one mesh already in NDC (x right, y down, z depth).

    Args:
        verts: (N, 3) NDC vertices.
        faces: (F, 3) faces; no zero-area faces (trimesh cannot intersect them).
    """

    def __init__(self, verts: torch.Tensor, faces: torch.Tensor) -> None:
        self.verts = _numpy(verts)
        self.faces = faces.cpu().numpy()
        self.intersector = RayMeshIntersector(_TriangleSoup(self.verts, self.faces))

    def zbuffer(self, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """``(hit (H, W) bool, depth (H, W))``: nearest hit of a +z ray through each centre."""
        px, py = pixel_grid(height, width)
        start = self.verts[:, 2].min() - 1.0
        origins = np.stack((px.ravel(), py.ravel(), np.full(px.size, start)), -1)
        directions = np.tile([0.0, 0.0, 1.0], (px.size, 1))
        _, ray, loc = self.intersector.intersects_id(
            origins, directions, multiple_hits=True, return_locations=True
        )
        depth = np.full(px.size, np.inf)
        np.minimum.at(depth, ray, loc[:, 2])
        return np.isfinite(depth).reshape(height, width), depth.reshape(height, width)

    def vertex_visible(self, offset: float = 1e-7) -> np.ndarray:
        """``(N,)`` bool: a ray from ``offset`` in front of the vertex towards the camera (-z)
        hits no face that does not have the vertex as a corner.

        Faces around the vertex are left out because a ray leaving a vertex can only graze
        them (they meet the ray at the vertex itself, within trimesh's tolerance); the offset
        keeps hits at the vertex's own depth (a coincident surface) from counting.
        """
        origins = self.verts - np.array([0.0, 0.0, offset])
        directions = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
        tri, ray = self.intersector.intersects_id(origins, directions, multiple_hits=True)
        incident = (self.faces[tri] == ray[:, None]).any(axis=1)
        hidden = np.zeros(len(origins), dtype=bool)
        hidden[ray[~incident]] = True
        return ~hidden
