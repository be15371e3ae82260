r"""``fit(tracks)``: NR-SfM with one set of defaults, from 2D tracks to shapes and cameras.

1. :func:`rigid_factorization` at rank :math:`\min(3(K + 1), P - 1, 2F)` (the rank of a
   template and K modes, as in Dai, Li & He's camera estimate) gives the cameras.
2. :func:`prior_free_shapes` gives every frame's shape for those cameras (the nuclear-norm
   shapes of Dai, Li & He).
3. Their mean and K leading principal modes start :func:`fit_shape_model`
   (``init="prior_free"``), which refines template and basis, and so every frame's camera,
   through :class:`~ttp.solvers.PoseDeformSolver`.
4. :func:`prior_free_shapes` once more, for the refined cameras and with the refined model's
   projections in place of the tracks (so noise and missing entries take the model's
   estimate), gives the shapes.
5. :func:`robust_object_frame` rotates each frame's shape into the frame in which most
   points move least, the frame of the shapes and rotations returned.

Without ``k``, K is the number of principal modes that hold 99% of the variance of the
step-2 shapes about their mean (computed at the rank of K = 15, capped at 15).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ttp.geometry.validation import ShapeError, check_tensor

from ._checks import _check_points, _check_values, _masked, _non_negative_float, _positive_int
from .factorization import rigid_factorization
from .fitting import FitHistory, fit_shape_model
from .frame import robust_object_frame
from .prior_free import prior_free_shapes

__all__ = ["NRSfMResult", "choose_num_modes", "fit"]

#: the largest K that ``fit`` chooses by itself
MAX_AUTO_MODES = 15
#: the share of the shapes' variance that the chosen modes hold
AUTO_MODES_ENERGY = 0.99


@dataclass(frozen=True)
class NRSfMResult:
    """The output of :func:`fit`.

    Attributes:
        shapes: (F, P, 3) each frame's shape in the object frame (:func:`robust_object_frame`:
            the frame in which most points move least), in the units of the points (scale
            applied, each frame's centroid removed).
        shapes_camera: (F, P, 3) the same in the camera frame: x, y the refined model's
            projections (the image points up to the fit's residual; a frame whose final
            solve did not converge keeps its visible image points), z the depth.
        rotation: (F, 3, 3) object-to-camera rotations: ``shapes_camera[f]`` is
            ``shapes[f] @ rotation[f].mT`` up to a per-frame offset.
        translation: (F, 2) translations, in the units of the points.
        scale: (F,) scales.
        coefficients: (F, K) each frame's coefficients of the basis.
        template: (P, 3) the learned template, zero mean and unit RMS radius.
        basis: (K, P, 3) the learned modes, unit RMS each. Template, basis and coefficients
            are in the model's own frame: frame f's model shape, ``template +
            (coefficients[f, :, None, None] * basis).sum(0)``, projects through the rotation
            ``rotation[f] @ frame_rotation[f]`` with ``scale[f]`` and ``translation[f]``.
        frame_rotation: (F, 3, 3) the rotation of each frame from the model's frame into
            the object frame of ``shapes``.
        converged: (F,) whether each frame's final camera solve converged.
        num_modes: K.
        rank: the factorisation's rank.
        history: the :class:`FitHistory` of the refinement.
        seconds: the wall time of the whole fit.
    """

    shapes: torch.Tensor
    shapes_camera: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    scale: torch.Tensor
    coefficients: torch.Tensor
    template: torch.Tensor
    basis: torch.Tensor
    frame_rotation: torch.Tensor
    converged: torch.Tensor
    num_modes: int
    rank: int
    history: FitHistory
    seconds: float


def _default_rank(num_modes: int, frames: int, points: int) -> int:
    return max(3, min(3 * (num_modes + 1), points - 1, 2 * frames))


def choose_num_modes(shapes: torch.Tensor, energy: float = AUTO_MODES_ENERGY) -> int:
    """The number of principal modes of (F, P, 3) shapes about their mean that hold
    ``energy`` of their variance, from 1 to 15 (``MAX_AUTO_MODES``).

    Args:
        shapes: (F, P, 3) shapes (e.g. :func:`prior_free_shapes`, divided by the scales).
        energy: the share of the variance to hold, in (0, 1].

    Returns:
        K, from 1 to 15.

    Raises:
        ShapeError: ``shapes`` is not (F, P, 3).
        TypeError: a non-tensor or a non-floating dtype.
        ValueError: ``energy`` outside (0, 1], or non-finite shapes.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> modes = torch.randn(2, 8, 3, generator=g)
        >>> shapes = torch.randn(8, 3, generator=g) + torch.einsum(
        ...     "fk,kpd->fpd", torch.randn(50, 2, generator=g), modes)
        >>> choose_num_modes(shapes)
        2
    """
    check_tensor(shapes, "shapes", ("F", "P", 3))
    if isinstance(energy, bool) or not isinstance(energy, (int, float)) or not 0 < energy <= 1:
        raise ValueError(f"energy: expected a float in (0, 1], got {energy!r}")
    if not bool(torch.isfinite(shapes).all()):
        raise ValueError("shapes: expected finite values, got NaN or Inf")
    frames = shapes.shape[0]
    deviations = (shapes - shapes.mean(0)).reshape(frames, -1)
    power = torch.linalg.svdvals(deviations).square()
    share = power.cumsum(0) / power.sum().clamp(min=torch.finfo(power.dtype).tiny)
    count = int((share < energy).sum()) + 1
    return max(1, min(count, MAX_AUTO_MODES, len(power)))


def fit(
    tracks: torch.Tensor,
    k: int | None = None,
    visibility: torch.Tensor | None = None,
    *,
    gamma: float = 1e-3,
    iterations: int = 30,
    rank: int | None = None,
    generator: torch.Generator | None = None,
    progress: bool = False,
) -> NRSfMResult:
    r"""Every frame's 3D shape and camera from the 2D tracks of P points over F frames.

    The method of the module docstring, with no option to tune per sequence: on the five
    Akhter et al. benchmark sequences these defaults are the ones measured in the NR-SfM page
    of the docs.

    Args:
        tracks: (F, P, 2) image points; NaN marks a missing entry (when ``visibility`` is
            None).
        k: K, the number of deformation modes; None chooses it (:func:`choose_num_modes`).
        visibility: (F, P) weights in [0, 1], 0 for a missing entry (a bool mask is 0/1,
            another floating dtype is cast to the tracks'); None takes 1 where both
            coordinates of ``tracks`` are finite and 0 elsewhere.
        gamma: the dimensionless ridge weight of the refinement (see :func:`fit_shape_model`).
        iterations: the refinement's cost evaluations (each one solve of all frames).
        rank: the factorisation's rank; default :math:`\max(3, \min(3(K + 1), P - 1, 2F))`.
        generator: the random generator of the factorisation's restarts (CPU); None seeds
            one with 0, so the fit is deterministic.
        progress: show a progress bar.

    Returns:
        :class:`NRSfMResult`.

    Raises:
        ShapeError: ``tracks`` is not (F, P, 2) with F >= 2 and P >= 4, or ``visibility``
            not (F, P).
        TypeError: a non-tensor, a non-floating dtype, mixed devices, or a ``generator``
            that is not a :class:`torch.Generator`.
        ValueError: a bad option (``k`` above min(F, 3P) included), or non-finite visible
            points (with ``visibility`` given), or visibilities outside [0, 1].

    Example:
        >>> from ttp.geometry import WeakPerspectiveCamera, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> kw = {"generator": g, "dtype": torch.float64}
        >>> shapes = torch.randn(12, 3, **kw) + 0.3 * torch.randn(40, 1, 1, **kw) * torch.randn(
        ...     12, 3, **kw)
        >>> cam = WeakPerspectiveCamera(random_rotation(40, **kw),
        ...                             torch.zeros(40, 2, dtype=torch.float64),
        ...                             torch.ones(40, dtype=torch.float64))
        >>> result = fit(cam.project(shapes), k=1, iterations=5)
        >>> result.shapes.shape, result.num_modes
        (torch.Size([40, 12, 3]), 1)
    """
    start = time.perf_counter()
    if visibility is None and isinstance(tracks, torch.Tensor):
        visibility = torch.isfinite(tracks).all(-1).to(tracks.dtype)
    tracks, visibility = _check_points(tracks, visibility, "tracks")
    frames, points = visibility.shape
    if frames < 2 or points < 4:
        raise ShapeError(
            f"tracks: expected at least 2 frames of 4 points (F >= 2, P >= 4), got "
            f"{tuple(tracks.shape)}"
        )
    _check_values(tracks, visibility, "tracks")
    if k is not None:
        k = _positive_int(k, "k", minimum=0)
        if k > min(frames, 3 * points):
            raise ValueError(
                f"k: expected at most min(F, 3P) = {min(frames, 3 * points)} modes, got {k}"
            )
    gamma = _non_negative_float(gamma, "gamma")
    iterations = _positive_int(iterations, "iterations")
    if rank is not None:
        _positive_int(rank, "rank", minimum=3)
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    elif not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator, got {type(generator).__name__}")
    if k is None:
        probe_rank = rank or _default_rank(MAX_AUTO_MODES, frames, points)
        seed = generator.get_state()
        probe = rigid_factorization(tracks, visibility, rank=probe_rank, generator=generator)
        generator.set_state(seed)
        first = prior_free_shapes(
            tracks, probe.rotation, probe.scale, probe.translation, visibility
        ).shapes
        k = choose_num_modes(first / probe.scale[:, None, None])
    if rank is None:
        rank = _default_rank(k, frames, points)
    model, history = fit_shape_model(
        tracks,
        visibility,
        num_modes=k,
        iterations=iterations,
        gamma=gamma,
        rank=rank,
        init="prior_free",
        generator=generator,
        progress=progress,
        warm_start=True,
    )
    with torch.no_grad():
        masked = _masked(tracks, visibility)
        out = model.solve(masked, visibility)
        # the refined model's projections are the estimate of the noise-free tracks, missing
        # entries included; a frame whose solve failed keeps its own visible points
        denoised = torch.where(out.converged[:, None, None], out.projected, masked)
        seen = torch.where(out.converged[:, None], torch.ones_like(visibility), visibility)
        final = prior_free_shapes(denoised, out.rotation, out.scale, out.translation, seen)
        frame = robust_object_frame(final.shapes)
    return NRSfMResult(
        shapes=frame.shapes,
        shapes_camera=final.shapes_camera,
        rotation=out.rotation @ frame.rotation.mT,
        translation=out.translation,
        scale=out.scale,
        coefficients=out.coefficients,
        template=model.normalized_template().detach(),
        basis=model.normalized_basis().detach(),
        frame_rotation=frame.rotation,
        converged=out.converged,
        num_modes=k,
        rank=rank,
        history=history,
        seconds=time.perf_counter() - start,
    )
