"""Input builders for the solver tests and benchmarks (PyTorch3D style).

Everything here is deterministic given a seeded ``torch.Generator``; tensors are built in
float64 and cast at the end, so a float32 problem is the rounded float64 one.

- :func:`icosphere_template`: the (642, 3) stretched, normalised icosphere template.
- :func:`identifiable_basis`: a deformation basis with no affine component, so that no mode is
  confusable with the camera.
- :func:`random_cameras`, :func:`rigid_problem`, :func:`deform_problem`: ground-truth cameras and
  the 2D points they produce, optionally with noise, outliers (zero visibility, uniform garbage)
  and random visibilities.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from ttp.geometry import WeakPerspectiveCamera, normalize_verts, random_rotation

#: the icosphere's stretch before normalisation (an ellipsoid with three distinct axes, so that
#: no rotation maps it onto itself except the identity and the half-turns about its axes)
TEMPLATE_STRETCH = (0.6, 1.2, 0.7)


class Problem(NamedTuple):
    """A batch of solver inputs and the ground truth that produced them.

    Attributes:
        points2d: (B, N, 2) image points.
        template: (N, 3) template.
        basis: (K, N, 3) deformation basis, or None (rigid).
        visibility: (B, N) visibilities, or None (all ones).
        rotation: (B, 3, 3) true rotations.
        translation: (B, 2) true translations.
        scale: (B,) true scales.
        coefficients: (B, K) true coefficients (K = 0 when rigid).
    """

    points2d: torch.Tensor
    template: torch.Tensor
    basis: torch.Tensor | None
    visibility: torch.Tensor | None
    rotation: torch.Tensor
    translation: torch.Tensor
    scale: torch.Tensor
    coefficients: torch.Tensor

    @property
    def camera(self) -> WeakPerspectiveCamera:
        return WeakPerspectiveCamera(self.rotation, self.translation, self.scale)

    def camera_tuple(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(rotation, translation, scale)``."""
        return self.rotation, self.translation, self.scale

    def to(self, dtype: torch.dtype, device: torch.device | str = "cpu") -> Problem:
        return Problem(*(None if x is None else x.to(device=device, dtype=dtype) for x in self))

    def inputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """``(points2d, template, basis, visibility)``, the arguments of PoseDeformSolver."""
        return self.points2d, self.template, self.basis, self.visibility


@functools.lru_cache(maxsize=2)
def _icosphere(subdivisions: int) -> torch.Tensor:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    verts = torch.as_tensor(mesh.vertices, dtype=torch.float64)
    return normalize_verts(verts * torch.tensor(TEMPLATE_STRETCH, dtype=torch.float64))


def icosphere_template(
    *, subdivisions: int = 3, dtype: torch.dtype = torch.float64, device="cpu"
) -> torch.Tensor:
    """(642, 3) for subdivisions=3: a trimesh icosphere stretched by :data:`TEMPLATE_STRETCH`
    and normalised (zero mean, unit RMS radius)."""
    return _icosphere(subdivisions).to(dtype=dtype, device=device).clone()


def identifiable_basis(
    template: torch.Tensor,
    num_modes: int,
    *,
    generator: torch.Generator,
    rms: float = 0.1,
    frequency: float = 2.5,
) -> torch.Tensor:
    r"""(K, N, 3) smooth random deformations with no affine part.

    Mode k, coordinate d is :math:`\sin(T F_{kd} + \phi_{kd})` with :math:`F_{kd} \sim
    \text{frequency}\cdot N(0, I_3)` and :math:`\phi_{kd} \sim U[0, 2\pi)`, with its least-squares
    projection on the span of ``[T, 1]`` removed (so no mode is an affine map of the template,
    which a camera could imitate), then scaled to RMS ``rms`` over the vertices.
    """
    T = template.detach().to(torch.float64).cpu()
    n = T.shape[0]
    F = frequency * torch.randn(num_modes, 3, 3, generator=generator, dtype=torch.float64)
    phase = 2 * torch.pi * torch.rand(num_modes, 1, 3, generator=generator, dtype=torch.float64)
    modes = torch.sin(torch.einsum("ni,kid->knd", T, F) + phase)  # (K, N, 3)
    affine = torch.cat((T, torch.ones(n, 1, dtype=torch.float64)), -1)  # (N, 4)
    Q, _ = torch.linalg.qr(affine)
    modes = modes - Q @ (Q.T @ modes)
    modes = modes * (rms / modes.pow(2).sum(-1).mean(-1).sqrt())[:, None, None]
    return modes.to(dtype=template.dtype, device=template.device)


def random_points(
    n: int, *, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """(n, 3) anisotropic Gaussian points (std 0.6, 1.2, 0.7), normalised: a small generic
    template."""
    X = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return normalize_verts(X * torch.tensor(TEMPLATE_STRETCH, dtype=torch.float64)).to(dtype)


def random_cameras(
    batch: int,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    scale_range: tuple[float, float] = (0.4, 0.8),
    translation_std: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Uniformly random rotations (upside-down views included), translations ~ N(0, std^2),
    scales uniform in ``scale_range``: ``(rotation (B, 3, 3), translation (B, 2), scale (B,))``."""
    R = random_rotation(batch, generator=generator, dtype=torch.float64)
    t = translation_std * torch.randn(batch, 2, generator=generator, dtype=torch.float64)
    lo, hi = scale_range
    s = lo + (hi - lo) * torch.rand(batch, generator=generator, dtype=torch.float64)
    return R.to(dtype), t.to(dtype), s.to(dtype)


def _observe(
    vertices: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    s: torch.Tensor,
    *,
    generator: torch.Generator,
    noise: float,
    outliers: float,
    random_visibility: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Project float64 (B, N, 3) vertices, add noise, outliers and visibilities."""
    batch, n, _ = vertices.shape
    u = WeakPerspectiveCamera(R, t, s).project(vertices)
    if noise:
        u = u + noise * torch.randn(u.shape, generator=generator, dtype=torch.float64)
    visibility = None
    if random_visibility:
        visibility = torch.rand(batch, n, generator=generator, dtype=torch.float64)
    if outliers:
        count = round(outliers * n)
        order = torch.rand(batch, n, generator=generator, dtype=torch.float64).argsort(-1)
        bad = torch.zeros(batch, n, dtype=torch.bool).scatter_(1, order[:, :count], True)
        garbage = 2 * torch.rand(batch, n, 2, generator=generator, dtype=torch.float64) - 1
        u = torch.where(bad[..., None], garbage, u)
        visibility = torch.ones(batch, n, dtype=torch.float64) if visibility is None else visibility
        visibility = torch.where(bad, torch.zeros_like(visibility), visibility)
    return u, visibility


def rigid_problem(
    batch: int,
    points3d: torch.Tensor,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    noise: float = 0.0,
    outliers: float = 0.0,
    random_visibility: bool = False,
    scale_range: tuple[float, float] = (0.4, 0.8),
) -> Problem:
    """B views of the rigid ``points3d`` (N, 3) by :func:`random_cameras`.

    Args:
        noise: std of the Gaussian noise added to the 2D points.
        outliers: the fraction of points per view replaced by uniform garbage in [-1, 1]^2 and
            given zero visibility.
        random_visibility: give the (other) points visibilities uniform in [0, 1).
    """
    X = points3d.detach().to(torch.float64).cpu()
    R, t, s = random_cameras(batch, generator=generator, scale_range=scale_range)
    u, v = _observe(
        X.expand(batch, *X.shape),
        R,
        t,
        s,
        generator=generator,
        noise=noise,
        outliers=outliers,
        random_visibility=random_visibility,
    )
    c = torch.zeros(batch, 0, dtype=torch.float64)
    return Problem(u, X, None, v, R, t, s, c).to(dtype)


def deform_problem(
    batch: int,
    template: torch.Tensor,
    basis: torch.Tensor,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    coefficient_std: float = 1.0,
    noise: float = 0.0,
    outliers: float = 0.0,
    random_visibility: bool = False,
    scale_range: tuple[float, float] = (0.4, 0.8),
) -> Problem:
    """B views of ``template + basis @ c`` with ``c ~ N(0, coefficient_std^2)`` (see
    :func:`rigid_problem` for the other arguments)."""
    T = template.detach().to(torch.float64).cpu()
    Bs = basis.detach().to(torch.float64).cpu()
    k = Bs.shape[0]
    c = coefficient_std * torch.randn(batch, k, generator=generator, dtype=torch.float64)
    R, t, s = random_cameras(batch, generator=generator, scale_range=scale_range)
    vertices = T + torch.einsum("knd,bk->bnd", Bs, c)
    u, v = _observe(
        vertices,
        R,
        t,
        s,
        generator=generator,
        noise=noise,
        outliers=outliers,
        random_visibility=random_visibility,
    )
    return Problem(u, T, Bs, v, R, t, s, c).to(dtype)


def small_deform_problem(
    batch: int = 2,
    n: int = 12,
    k: int = 2,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    noise: float = 0.02,
    random_visibility: bool = True,
) -> Problem:
    """A small noisy problem (non-zero residuals) for gradchecks and reference comparisons:
    random points, a random Gaussian basis of RMS 0.2 with coefficients of std 0.5, visibilities
    uniform in [0.3, 1)."""
    T = random_points(n, generator=generator)
    basis = 0.2 * torch.randn(k, n, 3, generator=generator, dtype=torch.float64)
    p = deform_problem(
        batch,
        T,
        basis,
        generator=generator,
        coefficient_std=0.5,
        noise=noise,
        random_visibility=False,
    )
    v = None
    if random_visibility:
        v = 0.3 + 0.7 * torch.rand(batch, n, generator=generator, dtype=torch.float64)
    return p._replace(visibility=v).to(dtype)


#: the degenerate samples of :func:`degenerate_problem`, in batch order after the good one
DEGENERATE_CASES = (
    "all_invisible",
    "three_effective_points",
    "coincident_points3d",
    "coincident_points2d",
    "collinear_points3d",
)


def degenerate_problem(
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    n: int = 12,
    k: int = 2,
    cases: tuple[str, ...] = DEGENERATE_CASES,
) -> tuple[Problem, torch.Tensor]:
    """A batch whose sample 0 is a good noisy problem and each further sample one degenerate
    case of ``cases`` (see :data:`DEGENERATE_CASES`), with a per-sample template (B, N, 3) and
    basis (B, K, N, 3) so that one batch holds them all.

    - ``all_invisible``: every visibility zero.
    - ``three_effective_points``: three points visible, the rest at zero visibility.
    - ``coincident_points3d``: every template point (and the basis) at one point.
    - ``coincident_points2d``: every image point at one point.
    - ``collinear_points3d``: the template points on a line through the origin (the basis zero;
      an offset line would pin the rotation about it when the translation is held fixed).

    Returns:
        The problem and the (B,) bool mask of the degenerate samples.
    """
    unknown = set(cases) - set(DEGENERATE_CASES)
    if unknown:
        raise ValueError(f"cases: unknown {sorted(unknown)}, expected some of {DEGENERATE_CASES}")
    batch = 1 + len(cases)
    p = small_deform_problem(batch, n, k, generator=generator, noise=0.02)
    u = p.points2d.clone()
    T = p.template.expand(batch, n, 3).clone()
    basis = p.basis.expand(batch, *p.basis.shape).clone()
    v = p.visibility.clone()
    for i, case in enumerate(cases, start=1):
        if case == "all_invisible":
            v[i] = 0.0
        elif case == "three_effective_points":
            v[i, 3:] = 0.0
        elif case == "coincident_points3d":
            T[i] = T[i, :1]
            basis[i] = 0.0
        elif case == "coincident_points2d":
            u[i] = u[i, :1]
        elif case == "collinear_points3d":
            direction = torch.randn(3, generator=generator, dtype=torch.float64)
            line = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)[:, None]
            T[i] = line * direction
            basis[i] = 0.0
    degenerate = torch.arange(batch) > 0
    return p._replace(points2d=u, template=T, basis=basis, visibility=v).to(dtype), degenerate
