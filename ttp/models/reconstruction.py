r"""What the mesh reconstructors of this package return, and the renders they share.

:class:`~ttp.models.TTP` and :class:`~ttp.models.CMRBaseline` both map images to a
:class:`Reconstruction`: per-vertex image points and visibilities (TTP regresses them; the
baseline has only the projection of its mesh), a weak-perspective camera, deformation
coefficients, the reconstructed vertices and their projection. :func:`render_reconstruction`
renders it (soft silhouette, texture from the input image at the image points, the same
texture seen from the mirrored camera), so the trainer and the evaluation treat both models
alike.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn

from ttp.geometry import WeakPerspectiveCamera, so3_exp
from ttp.geometry.validation import check_faces, check_tensor
from ttp.render import (
    rasterize,
    render_mirrored_texture,
    render_texture,
    soft_silhouette,
    visible_vertices,
)

from .encoder import INFERENCE_COPY_TRAIN, ResNet18Encoder

__all__ = [
    "MeshReconstructor",
    "Reconstruction",
    "Renders",
    "canonical_view",
    "render_reconstruction",
    "silhouette_sigma",
]

#: the silhouette sharpness of :func:`silhouette_sigma`, in squared pixels: at 128 px it is
#: ``0.4 (2 / 128)^2 = 9.8e-5``, about the ``1e-4`` of :func:`~ttp.render.soft_silhouette`
SIGMA_PIXELS2 = 0.4


@dataclass(frozen=True)
class Renders:
    """Renders of a :class:`Reconstruction` (:func:`render_reconstruction`).

    Attributes:
        silhouette: (B, S, S) soft silhouette in [0, 1], or None when not asked for.
        texture: (B, C, S, S) the mesh textured by the input image at its image points (zero
            on the background), or None when not asked for.
        texture_mask: (B, S, S) hard mask of ``texture``, or None.
        mirrored_texture: (B, C, S, S) the same texture seen from the mirrored camera, to
            compare with the flipped image, or None.
        mirrored_mask: (B, S, S) hard mask of ``mirrored_texture``, or None.
        visible: (B, N) bool, the vertices the z-buffer of ``texture`` sees, or None.
    """

    silhouette: torch.Tensor | None = None
    texture: torch.Tensor | None = None
    texture_mask: torch.Tensor | None = None
    mirrored_texture: torch.Tensor | None = None
    mirrored_mask: torch.Tensor | None = None
    visible: torch.Tensor | None = None


@dataclass(frozen=True)
class Reconstruction:
    """The output of a mesh reconstructor for a batch of B images.

    Attributes:
        points2d: (B, N, 2) each vertex's image point, NDC (TTP's regressed :math:`u`; the
            projection ``projected`` for a model that regresses no points).
        visibility: (B, N) each vertex's visibility in [0, 1] (TTP's regressed :math:`v`), or
            None for a model that predicts none.
        camera: B weak-perspective cameras.
        coefficients: (B, K) deformation coefficients (K = 0 for a rigid model and for a
            model that regresses vertices directly).
        vertices: (B, N, 3) reconstructed vertices, object frame.
        projected: (B, N, 2) ``camera.project(vertices)``, NDC.
        converged: (B,) bool, whether the per-image solve converged (all True for a model
            without a solver).
        renders: the :class:`Renders`, when asked for.
    """

    points2d: torch.Tensor
    visibility: torch.Tensor | None
    camera: WeakPerspectiveCamera
    coefficients: torch.Tensor
    vertices: torch.Tensor
    projected: torch.Tensor
    converged: torch.Tensor
    renders: Renders | None = None

    @property
    def u(self) -> torch.Tensor:
        """(B, N, 2) ``points2d``, the paper's :math:`u`."""
        return self.points2d

    @property
    def v(self) -> torch.Tensor | None:
        """(B, N) ``visibility``, the paper's :math:`v`."""
        return self.visibility

    @property
    def verts_ndc(self) -> torch.Tensor:
        """(B, N, 3) the vertices in the rasteriser's NDC, ``projected`` and the depth."""
        return self.camera.transform_points(self.vertices)

    def with_renders(self, renders: Renders) -> Reconstruction:
        """The same reconstruction carrying ``renders``."""
        return Reconstruction(
            self.points2d,
            self.visibility,
            self.camera,
            self.coefficients,
            self.vertices,
            self.projected,
            self.converged,
            renders,
        )


def silhouette_sigma(image_size: int) -> float:
    r"""The soft-silhouette sharpness used here: 0.4 squared pixels, in NDC units.

    .. math::
        \sigma = 0.4 \, (2 / S)^2

    so the silhouette's soft edge is about one pixel wide at every resolution.

    Args:
        image_size: the render size ``S`` in pixels.

    Returns:
        :math:`\sigma` in squared NDC units.

    Example:
        >>> silhouette_sigma(128)
        9.765625e-05
    """
    if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 1:
        raise ValueError(f"image_size: expected a positive int, got {image_size!r}")
    return SIGMA_PIXELS2 * (2.0 / image_size) ** 2


def _check_sigma(sigma: object) -> None:
    """Refuse a silhouette sharpness that is not None or a positive finite number."""
    if sigma is not None and (
        isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not 0 < sigma < math.inf
    ):
        raise ValueError(f"sigma: expected a positive finite number or None, got {sigma!r}")


def canonical_view(
    dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    r"""The rotation both reconstructors start from: an oblique view of the canonical frame.

    In the canonical object frame (``x`` left-right, front at ``-y``, up ``+z``) it is a side
    view (front to the image's left, up to the image's top) turned by 45 degrees of azimuth
    and seen from 30 degrees above: a generic view, in which no two vertices of a symmetric
    template project to the same point.

    .. math::
        R_0 = R_x(30^\circ)\, S\, R_z(45^\circ), \qquad
        S = \begin{pmatrix} 0 & 1 & 0 \\ 0 & 0 & -1 \\ -1 & 0 & 0 \end{pmatrix}

    Args:
        dtype: the floating dtype.
        device: the device.

    Returns:
        (3, 3) the rotation, object to camera.

    Example:
        >>> R = canonical_view(torch.float64)
        >>> torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64))
        True
    """
    side = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]], dtype=torch.float64)
    tilt = so3_exp(torch.tensor([math.radians(30.0), 0.0, 0.0], dtype=torch.float64))
    turn = so3_exp(torch.tensor([0.0, 0.0, math.radians(45.0)], dtype=torch.float64))
    return (tilt @ side @ turn).to(dtype=dtype, device=device)


def render_reconstruction(
    reconstruction: Reconstruction,
    faces: torch.Tensor,
    image: torch.Tensor | None = None,
    *,
    size: int | None = None,
    sigma: float | None = None,
    silhouette: bool = True,
    texture: bool = True,
    mirrored: bool = True,
    cull_backfaces: bool = False,
) -> Renders:
    r"""Render a reconstruction: its soft silhouette and, from ``image``, its textures.

    This is the training loop's render, so it reads no values: the renderers run with
    ``check=False`` (a non-finite vertex covers no pixel; the losses check what they are
    given, and the trainer skips a step whose gradient is not finite).

    The silhouette is :func:`~ttp.render.soft_silhouette` of the projected mesh; with
    ``cull_backfaces`` the faces turned away from the camera are left out, which halves its
    cost and leaves the hard silhouette of a closed mesh unchanged, but softens its rim (the
    back faces beside the rim add coverage there: about 0.02 mean absolute difference at
    16 to 64 px). The texture is
    :func:`~ttp.render.render_texture`: each vertex carries its image point
    ``reconstruction.points2d`` as texture coordinate into ``image``; the mirrored texture is
    :func:`~ttp.render.render_mirrored_texture`, to compare with ``image.flip(-1)``. The
    z-buffer of the texture render also gives the visible vertices
    (:func:`~ttp.render.vertex_visibility`, the target of the visibility loss).

    Args:
        reconstruction: B reconstructions with N vertices.
        faces: (F, 3) int64 faces of the mesh.
        image: (B, C, H, W) the input images, needed for the textures.
        size: the render size ``S`` (square); None for the width of ``image`` (64 without
            an image).
        sigma: the silhouette sharpness; None for :func:`silhouette_sigma` of ``size``.
        silhouette: render the silhouette.
        texture: render the texture (and the visible vertices).
        mirrored: render the mirrored texture.
        cull_backfaces: leave the back faces out of the silhouette.

    Returns:
        The :class:`Renders` (what was not asked for is None).

    Raises:
        ValueError: textures asked for without an image.

    Example:
        >>> from ttp.models.ttp_model import TTP
        >>> from ttp.models.encoder import ResNet18Encoder
        >>> import trimesh
        >>> sphere = trimesh.creation.icosphere(subdivisions=1)
        >>> verts = torch.as_tensor(sphere.vertices, dtype=torch.float32)
        >>> faces = torch.as_tensor(sphere.faces)
        >>> _ = torch.manual_seed(0)
        >>> model = TTP(verts, faces, num_basis=2, encoder=ResNet18Encoder(width=4))
        >>> image = torch.rand(2, 3, 32, 32)
        >>> renders = render_reconstruction(model(image), faces, image, mirrored=False)
        >>> renders.silhouette.shape, renders.texture.shape, renders.mirrored_texture
        (torch.Size([2, 32, 32]), torch.Size([2, 3, 32, 32]), None)
    """
    if not isinstance(reconstruction, Reconstruction):
        raise TypeError(
            f"reconstruction: expected a Reconstruction, got {type(reconstruction).__name__}"
        )
    check_faces(faces, reconstruction.vertices.shape[1])
    if (texture or mirrored) and image is None:
        raise ValueError(
            "image: the textures need the input images; pass texture=False, "
            "mirrored=False to render only the silhouette"
        )
    if image is not None:
        check_tensor(
            image, "image", ("B", None, None, None), sizes={"B": reconstruction.vertices.shape[0]}
        )
    if size is None:
        size = 64 if image is None else image.shape[-1]
    sigma = silhouette_sigma(size) if sigma is None else sigma
    verts_ndc = reconstruction.verts_ndc
    sil = None
    if silhouette:
        sil = soft_silhouette(
            verts_ndc, faces, size, sigma, cull_backfaces=cull_backfaces, check=False
        )
    tex = tex_mask = mir = mir_mask = visible = None
    points = reconstruction.points2d
    if texture:
        fragments = rasterize(verts_ndc, faces, size, check=False)
        tex, tex_mask = render_texture(
            verts_ndc, faces, image, points, size, fragments=fragments, check=False
        )
        visible = visible_vertices(fragments, faces, verts_ndc.shape[1])
    if mirrored:
        mir, mir_mask = render_mirrored_texture(
            reconstruction.camera, reconstruction.vertices, faces, image, points, size, check=False
        )
    return Renders(sil, tex, tex_mask, mir, mir_mask, visible)


class MeshReconstructor(nn.Module):
    """What :class:`~ttp.models.TTP` and :class:`~ttp.models.CMRBaseline` share: the mesh.

    Holds the template (a parameter when learned, initialised from the given one), the
    initial template (a buffer: the ARAP reference and the unit of the vertex error) and the
    faces, and renders reconstructions. Subclasses implement ``forward(image, *, deform,
    render, render_size)`` and ``image_points(image)``.

    Args:
        template: (N, 3) template vertices, normalised (zero mean, unit RMS radius).
        faces: (F, 3) int64 faces, counter-clockwise seen from outside.
        learn_template: make the template a parameter.
    """

    template_init: torch.Tensor
    faces: torch.Tensor
    #: whether the model regresses its own image points (TTP) or only projects its mesh (CMR)
    regresses_points: bool = False

    def __init__(
        self, template: torch.Tensor, faces: torch.Tensor, *, learn_template: bool = True
    ) -> None:
        super().__init__()
        check_tensor(template, "template", ("N", 3))
        if template.shape[0] < 3:
            raise ValueError(f"template: expected at least 3 vertices, got {template.shape[0]}")
        check_faces(faces, template.shape[0])
        verts = template.detach().clone()
        self.register_buffer("template_init", verts.clone())
        self.register_buffer("faces", faces.detach().to(torch.int64).clone())
        if learn_template:
            self.template = nn.Parameter(verts)
        else:
            self.register_buffer("template", verts)

    @property
    def num_verts(self) -> int:
        """N, the number of vertices."""
        return self.template_init.shape[0]

    def for_inference(
        self, *, channels_last: bool = True, bfloat16: bool = False
    ) -> MeshReconstructor:
        """A copy for inference only: eval mode, no parameter requiring gradients, and the
        encoder's :meth:`~ttp.models.ResNet18Encoder.for_inference` copy (batch norms folded,
        channels-last, optionally bfloat16 convolutions). The solve, the mesh and the renders
        are unchanged and stay in the model's dtype. This model is unchanged.

        Args:
            channels_last: see :meth:`~ttp.models.ResNet18Encoder.for_inference`.
            bfloat16: see :meth:`~ttp.models.ResNet18Encoder.for_inference`.

        Returns:
            The new model, of this model's class; it refuses ``train()`` and gradients to the
            image, and its state dict is not this model's (save this one, then copy).

        Raises:
            TypeError: the model's ``encoder`` is not a ResNet18Encoder, or a flag is not a
                bool.
            ValueError: ``bfloat16`` for a model that is not float32.
        """
        encoder = getattr(self, "encoder", None)
        if not isinstance(encoder, ResNet18Encoder):
            raise TypeError(
                f"for_inference: expected the model's encoder to be a ResNet18Encoder, got "
                f"{type(encoder).__name__}"
            )
        fast = encoder.for_inference(channels_last=channels_last, bfloat16=bfloat16)
        model = copy.deepcopy(self, {id(encoder): fast})
        return model.eval().requires_grad_(False)

    def train(self, mode: bool = True) -> MeshReconstructor:
        if mode and getattr(getattr(self, "encoder", None), "inference_only", False):
            raise RuntimeError(INFERENCE_COPY_TRAIN)  # before any submodule changes mode
        return super().train(mode)

    def _check_image(self, image: object) -> None:
        check_tensor(image, "image", (None, 3, None, None))
        if image.dtype != self.template.dtype or image.device != self.template.device:
            raise TypeError(
                f"image: expected dtype {self.template.dtype} on {self.template.device} like "
                f"the model, got {image.dtype} on {image.device}"
            )

    def render(
        self,
        reconstruction: Reconstruction,
        image: torch.Tensor | None = None,
        *,
        size: int | None = None,
        sigma: float | None = None,
        silhouette: bool = True,
        texture: bool = True,
        mirrored: bool = True,
        cull_backfaces: bool = False,
    ) -> Renders:
        """:func:`render_reconstruction` with this model's faces."""
        return render_reconstruction(
            reconstruction,
            self.faces,
            image,
            size=size,
            sigma=sigma,
            silhouette=silhouette,
            texture=texture,
            mirrored=mirrored,
            cull_backfaces=cull_backfaces,
        )
