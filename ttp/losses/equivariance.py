r"""Equivariance of the regressed points under random affine image transforms, and the camera
flip term.

An affine image transform is a ``(B, 3, 3)`` matrix :math:`A` acting on homogeneous NDC points
(columns, last row ``0 0 1``): the content at NDC point :math:`x` of the input image is at
:math:`A x` in the output. NDC follows :doc:`/conventions`: x right, y down, pixel centres as in
``grid_sample(..., align_corners=False)``, so pixel :math:`(j, i)` (column, row) has centre
:math:`((2j + 1)/W - 1,\ (2i + 1)/H - 1)`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from ttp.geometry import WeakPerspectiveCamera, geodesic_distance
from ttp.geometry.validation import check_choice, check_rotation, check_tensor, check_values

from ._common import check_input, check_reduction, reduce_loss, weighted_mean

__all__ = [
    "AffineWarp",
    "camera_flip_loss",
    "equivariance_loss",
    "pixel_matrix_to_ndc",
    "random_affine_matrices",
    "random_affine_ndc",
    "warp_affine_ndc",
]

_PADDING = ("zeros", "border", "reflection")


class AffineWarp(NamedTuple):
    """Warped images and the affine transform that produced them.

    Attributes:
        images: (B, C, H, W) warped images.
        matrix: (B, 3, 3) transforms from NDC points of the input to NDC points of the output.
    """

    images: torch.Tensor
    matrix: torch.Tensor


def _affine_parts(matrix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The linear part (B, 2, 2) and the translation (B, 2) of (B, 3, 3) affine matrices."""
    return matrix[:, :2, :2], matrix[:, :2, 2]


def _ndc_from_pixel(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(3, 3) map from pixel coordinates (centre of pixel 0 at 0) to NDC, align_corners=False."""
    rows = [
        [2.0 / width, 0.0, 1.0 / width - 1.0],
        [0.0, 2.0 / height, 1.0 / height - 1.0],
        [0.0, 0.0, 1.0],
    ]
    return like.new_tensor(rows)


def _pixel_from_ndc(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(3, 3) the inverse of :func:`_ndc_from_pixel`."""
    rows = [
        [width / 2.0, 0.0, (width - 1) / 2.0],
        [0.0, height / 2.0, (height - 1) / 2.0],
        [0.0, 0.0, 1.0],
    ]
    return like.new_tensor(rows)


def pixel_matrix_to_ndc(matrix: torch.Tensor, height: int, width: int) -> torch.Tensor:
    r"""A pixel-coordinate affine transform of an ``H x W`` image, expressed in NDC.

    .. math::
        A_{\text{ndc}} = N A_{\text{pix}} N^{-1}, \qquad
        N = \begin{pmatrix} 2/W & 0 & 1/W - 1 \\ 0 & 2/H & 1/H - 1 \\ 0 & 0 & 1 \end{pmatrix}

    Pixel coordinates put the centre of pixel :math:`(j, i)` at :math:`(j, i)` (OpenCV's and
    kornia's convention); :math:`N` maps them to NDC pixel centres (``align_corners=False``).

    Args:
        matrix: (B, 3, 3) affine maps between pixel coordinates, source to destination (as
            ``kornia.augmentation.RandomAffine.transform_matrix``).
        height: H, the image height in pixels.
        width: W, the image width in pixels.

    Returns:
        (B, 3, 3) the same maps between NDC points.

    Example:
        >>> shift = torch.tensor([[[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> pixel_matrix_to_ndc(shift, 4, 8)[0]  # 2 pixels right is 0.5 NDC on a width of 8
        tensor([[1.0000, 0.0000, 0.5000],
                [0.0000, 1.0000, 0.0000],
                [0.0000, 0.0000, 1.0000]])
    """
    check_tensor(matrix, "matrix", ("B", 3, 3))
    return _ndc_from_pixel(height, width, matrix) @ matrix @ _pixel_from_ndc(height, width, matrix)


def warp_affine_ndc(
    images: torch.Tensor,
    matrix: torch.Tensor,
    *,
    mode: str = "bilinear",
    padding_mode: str = "zeros",
) -> torch.Tensor:
    r"""Warp images by affine transforms given in NDC: output(:math:`A x`) = input(:math:`x`).

    Each output pixel centre :math:`y` samples the input at :math:`A^{-1} y` with
    ``grid_sample(..., align_corners=False)``. Use it to warp masks (or any other per-pixel
    data) with the matrix of :func:`random_affine_ndc`.

    Args:
        images: (B, C, H, W) images.
        matrix: (B, 3, 3) affine transforms, NDC, last row ``0 0 1``; same dtype and device.
        mode: ``"bilinear"`` or ``"nearest"``.
        padding_mode: ``"zeros"``, ``"border"`` or ``"reflection"``.

    Returns:
        (B, C, H, W) warped images.

    Example:
        >>> image = torch.zeros(1, 1, 1, 4)
        >>> image[..., 1] = 1.0
        >>> shift = torch.tensor([[[1.0, 0.0, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> warp_affine_ndc(image, shift)  # a quarter of the width, one pixel, to the right
        tensor([[[[0., 0., 1., 0.]]]])
    """
    sizes = check_tensor(images, "images", ("B", "C", "H", "W"))
    matrix = check_input(matrix, "matrix", ("B", 3, 3), sizes, images, "images")
    check_choice(mode, "mode", ("bilinear", "nearest"))
    check_choice(padding_mode, "padding_mode", _PADDING)
    linear, shift = _affine_parts(matrix)
    inverse = torch.linalg.inv(linear)
    theta = torch.cat((inverse, -(inverse @ shift[..., None])), -1)  # (B, 2, 3)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode=mode, padding_mode=padding_mode, align_corners=False)


def _check_ranges(scale: tuple[float, float], degrees: float, translate: float) -> None:
    if not (len(scale) == 2 and 0 < scale[0] <= scale[1]):
        raise ValueError(f"scale: expected (low, high) with 0 < low <= high, got {scale!r}")
    if not degrees >= 0:
        raise ValueError(f"degrees: expected a non-negative angle, got {degrees!r}")
    if not 0 <= translate <= 1:
        raise ValueError(f"translate: expected a fraction in [0, 1], got {translate!r}")


def random_affine_matrices(
    batch: int,
    height: int,
    width: int,
    *,
    scale: tuple[float, float] = (0.7, 1.2),
    degrees: float = 40.0,
    translate: float = 0.15,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    r"""Random affine image transforms about the image centre, in NDC.

    The distribution of ``kornia.augmentation.RandomAffine`` (and torchvision's): an
    isotropic scale uniform in ``scale``, a rotation uniform in ``[-degrees, degrees]``, and a
    shift uniform in ``[-translate W, translate W]`` by ``[-translate H, translate H]`` pixels
    (a fraction of the image size, so 0.15 moves the content by up to 0.3 NDC units),
    composed about the image centre in pixel coordinates and expressed in NDC
    (:func:`pixel_matrix_to_ndc`). The draws come from ``generator`` only, on the CPU in
    float64, so a batch drawn once can be split between processes and the same seed gives
    the same transforms on every device.

    Args:
        batch: the number of transforms B.
        height: H, the image height.
        width: W, the image width.
        scale: the range of the scale factor.
        degrees: the largest rotation, in degrees.
        translate: the largest shift, as a fraction of the image width and height.
        generator: a CPU random generator; None uses torch's global one.
        dtype: the dtype of the result.
        device: the device of the result.

    Returns:
        (B, 3, 3) NDC transforms (use with :func:`warp_affine_ndc` and
        :func:`equivariance_loss`).

    Raises:
        ValueError: a range that is not ``0 < low <= high``, a negative ``degrees``, or a
            ``translate`` outside [0, 1].

    Example:
        >>> A = random_affine_matrices(4, 16, 16, generator=torch.Generator().manual_seed(0))
        >>> A.shape, bool((A[:, 2] == torch.tensor([0.0, 0.0, 1.0])).all())
        (torch.Size([4, 3, 3]), True)
    """
    _check_ranges(scale, degrees, translate)
    u = torch.rand(batch, 4, generator=generator, dtype=torch.float64)
    low, high = scale
    factor = low + (high - low) * u[:, 0]
    angle = torch.deg2rad(degrees * (2 * u[:, 1] - 1))
    shift_x = translate * width * (2 * u[:, 2] - 1)
    shift_y = translate * height * (2 * u[:, 3] - 1)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    cos, sin = factor * torch.cos(angle), factor * torch.sin(angle)
    pixel = torch.zeros(batch, 3, 3, dtype=torch.float64)
    pixel[:, 0, 0], pixel[:, 0, 1] = cos, -sin
    pixel[:, 1, 0], pixel[:, 1, 1] = sin, cos
    pixel[:, 0, 2] = cx + shift_x - (cos * cx - sin * cy)
    pixel[:, 1, 2] = cy + shift_y - (sin * cx + cos * cy)
    pixel[:, 2, 2] = 1.0
    return pixel_matrix_to_ndc(pixel, height, width).to(dtype=dtype, device=device)


def random_affine_ndc(
    images: torch.Tensor,
    *,
    scale: tuple[float, float] = (0.7, 1.2),
    degrees: float = 40.0,
    translate: float = 0.15,
    generator: torch.Generator | None = None,
    padding_mode: str = "zeros",
) -> AffineWarp:
    r"""Warp each image by a random affine transform; return the warped images and the matrix.

    The transforms are drawn by :func:`random_affine_matrices` (``kornia.augmentation.
    RandomAffine``'s distribution) and applied by :func:`warp_affine_ndc` (bilinear,
    ``align_corners=False``): the content at NDC point :math:`x` of ``images`` is at
    :math:`A x` in the warped images, so points regressed on the warped images should be the
    points of the originals mapped by :math:`A` (:func:`equivariance_loss`).

    Args:
        images: (B, C, H, W) images.
        scale: the range of the scale factor.
        degrees: the largest rotation, in degrees.
        translate: the largest shift, as a fraction of the image width and height.
        generator: a CPU random generator for reproducible draws; None draws from torch's
            global generator.
        padding_mode: ``"zeros"``, ``"border"`` or ``"reflection"``, for the pixels that come
            from outside the input.

    Returns:
        :class:`AffineWarp`: ``images`` (B, C, H, W) and ``matrix`` (B, 3, 3), both in the
        dtype and on the device of ``images``.

    Raises:
        ValueError: a range that is not ``0 < low <= high``, a negative ``degrees``, or a
            ``translate`` outside [0, 1].

    Example:
        >>> images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
        >>> out = random_affine_ndc(images, generator=torch.Generator().manual_seed(0))
        >>> out.images.shape, out.matrix.shape
        (torch.Size([2, 3, 16, 16]), torch.Size([2, 3, 3]))
        >>> again = random_affine_ndc(images, generator=torch.Generator().manual_seed(0))
        >>> torch.equal(out.matrix, again.matrix)
        True
    """
    check_tensor(images, "images", ("B", "C", "H", "W"))
    check_choice(padding_mode, "padding_mode", _PADDING)
    batch, _, height, width = images.shape
    matrix = random_affine_matrices(
        batch,
        height,
        width,
        scale=scale,
        degrees=degrees,
        translate=translate,
        generator=generator,
        dtype=images.dtype,
        device=images.device,
    )
    return AffineWarp(warp_affine_ndc(images, matrix, padding_mode=padding_mode), matrix)


def equivariance_loss(
    points_transformed: torch.Tensor,
    points: torch.Tensor,
    matrix: torch.Tensor,
    visibility: torch.Tensor | None = None,
    *,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""The points regressed on a transformed image against the transformed points.

    .. math::
        L = \frac{\sum_i v_i \,\| u'_i - (A u_i) \|^2}{\sum_i v_i}

    with :math:`u` the points regressed on the images, :math:`u'` those regressed on the
    images warped by :math:`A` (:func:`random_affine_ndc`), :math:`A u` the affine map of
    homogeneous NDC points. Both sides carry gradients; detach one to make it the target.

    Args:
        points_transformed: (B, N, 2) points regressed on the warped images, NDC.
        points: (B, N, 2) points regressed on the original images, NDC.
        matrix: (B, 3, 3) the transforms, NDC (last row ``0 0 1``).
        visibility: (B, N) weights in [0, 1] (e.g. the predicted visibilities, times whether
            :math:`A u_i` stays in the image), or None (all ones).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, NDC units squared.

    Note:
        Where the visibilities of a sample sum to 0 its loss is 0 with zero gradients.

    Example:
        >>> A = torch.tensor([[[0.0, -1.0, 0.1], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> u = torch.tensor([[[0.5, 0.0]]])
        >>> equivariance_loss(torch.tensor([[[0.1, 0.5]]]), u, A)
        tensor(0.)
    """
    sizes = check_tensor(points_transformed, "points_transformed", ("B", "N", 2))
    check_values(points_transformed, "points_transformed")
    ref, ref_name = points_transformed, "points_transformed"
    points = check_input(points, "points", ("B", "N", 2), sizes, ref, ref_name)
    matrix = check_input(matrix, "matrix", ("B", 3, 3), sizes, ref, ref_name)
    if visibility is not None:
        visibility = check_input(visibility, "visibility", ("B", "N"), sizes, ref, ref_name)
    check_reduction(reduction)
    linear, shift = _affine_parts(matrix)
    target = points @ linear.transpose(-1, -2) + shift[:, None, :]
    residual = points_transformed - target
    values = weighted_mean((residual * residual).sum(-1), visibility, dim=1)
    return reduce_loss(values, reduction)


def camera_flip_loss(
    rotation_flipped: torch.Tensor, rotation: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""The camera solved on the horizontally flipped image against the mirrored camera.

    .. math::
        L = d\big(R', \; P R P\big), \qquad P = \operatorname{diag}(-1, 1, 1)

    with :math:`d` the geodesic distance (:func:`ttp.geometry.geodesic_distance`, radians) and
    :math:`P R P` the rotation of the mirrored camera
    (:meth:`ttp.geometry.WeakPerspectiveCamera.mirror`): for a left-right symmetric object,
    the camera that sees the flipped image.

    Args:
        rotation_flipped: (B, 3, 3) rotations solved on the flipped images.
        rotation: (B, 3, 3) rotations solved on the original images.
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, radians.

    Raises:
        ValueError: a matrix that is not a rotation (:func:`ttp.geometry.check_rotation`: two
            reductions per argument, as the other losses check their values at the entry).

    Note:
        At distance 0 (and pi) the geodesic distance is not differentiable; its gradient is
        the zero subgradient there, finite (see :func:`ttp.geometry.geodesic_distance`).

    Example:
        >>> from ttp.geometry import so3_exp
        >>> R = so3_exp(torch.tensor([[0.1, 0.2, 0.3]]))
        >>> R_flipped = so3_exp(torch.tensor([[0.1, -0.2, -0.3]]))  # the mirrored rotation
        >>> camera_flip_loss(R_flipped, R).abs() < 1e-6
        tensor(True)
    """
    sizes = check_tensor(rotation_flipped, "rotation_flipped", ("B", 3, 3))
    check_rotation(rotation_flipped, "rotation_flipped")  # finite, orthonormal, det +1
    rotation = check_input(
        rotation, "rotation", ("B", 3, 3), sizes, rotation_flipped, "rotation_flipped"
    )
    check_rotation(rotation, "rotation")
    check_reduction(reduction)
    batch = rotation.shape[0]
    camera = WeakPerspectiveCamera(
        rotation, rotation.new_zeros(batch, 2), rotation.new_ones(batch), check=False
    )
    values = geodesic_distance(rotation_flipped, camera.mirror().rotation, check=False)
    return reduce_loss(values, reduction)
