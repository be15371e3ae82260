r"""The training objective of TTP and of the CMR baseline: the loss terms and their weights.

:class:`LossWeights` holds the weight of every term; :class:`TrainingObjective` computes them
for a batch, as one module (so that one ``DistributedDataParallel`` forward covers every model
call of a step: the reconstruction, the equivariance pass and the flipped copies).

The weights default to the recipe of the original TTP code on CUB (its README's command:
``--mask_loss_wt 2 --rigid_wt 3 --bdt_reg_wt 3 --tex_loss_wt 1 --tex_dt_loss_wt 1
--equiv_loss_wt 1 --vis_loss_wt 1 --arap_reg_wt 3 --def_loss_wt 5 --arap_basis_loss_wt 0.1``,
``--kp_loss_wt 30`` by default, ``--equiv_cam_loss_wt 0.1``), converted to the units of the
losses here where they differ by a known factor:

============================  =========  ==========================================================
term                          weight     conversion from the TTP recipe
============================  =========  ==========================================================
``mask``                      2          same L1 of silhouette and mask
``chamfer_consistency``       0.5        TTP's distance transform is in image widths (NDC / 2)
``chamfer_coverage``          0.5        TTP's 3 is on squared distances: 3 * 2d at d ~ 2 px
``cycle``                     3          same mean squared NDC residual
``arap``                      0.25       3 / 12: TTP's bird has RMS radius 0.29, energies ~ r^2
``deformation``               0.4        5 / 12, the same reason
``basis_arap``                0.01       0.1 / 12
``equivariance``              0.5        TTP's MSE averages the two coordinates, this sums them
``camera_flip``               0.05       TTP's 0.1 on the mean of rotation, translation and scale
``visibility``                0.1        TTP's 1 on an MSE; BCE here (twice the slope), lowered (*)
``texture``                   1          L1 here, LPIPS in TTP (no pretrained network offline)
``texture_ssim``              0          off (kornia SSIM, for runs that can afford it)
``keypoints``                 12         TTP's L1 averages coordinates and counts hidden points
``point_keypoints``           0          not in TTP: the keypoint term on the regressed points
``camera``                    0          not in TTP: supervision by the ground-truth camera
============================  =========  ==========================================================

(*) At the converted 0.5 the visibility term held the pose back in short runs from scratch
(synthetic birds, 64 px, width-16 encoder: train mask IoU 0.20 with it, 0.39 without it,
after 75 steps): its gradient reaches the shared encoder while the reconstruction, whose
z-buffer is its target, is still wrong. 0.1 keeps the term without that cost.

The terms (each computed only when its weight is positive and what it needs is there):

- ``mask``: :func:`~ttp.losses.mask_loss` of the soft silhouette and the mask;
- ``chamfer_consistency`` / ``chamfer_coverage``: the image points inside the mask, and the
  mask covered by them (:func:`~ttp.losses.chamfer_consistency_loss`,
  :func:`~ttp.losses.chamfer_coverage_loss` with every mask pixel);
- ``cycle``: :func:`~ttp.losses.cycle_loss` of the regressed points against the (detached)
  projection of the reconstruction (TTP only);
- ``visibility``: :func:`~ttp.losses.visibility_loss` against the z-buffer (TTP only);
- ``equivariance``: :func:`~ttp.losses.equivariance_loss` of the image points of randomly
  warped images against the warped (detached) image points;
- ``camera_flip``: the batch is doubled by its horizontally flipped copies (keypoints
  mirrored and permuted), every other term sees both halves, and
  :func:`~ttp.losses.camera_flip_loss` ties the cameras of the two halves;
- ``texture`` / ``texture_ssim``: :func:`~ttp.losses.texture_l1_loss` (and
  :func:`~ttp.losses.texture_ssim_loss`) of the texture render against the image and of the
  mirrored texture against the flipped image, half each, on the object's mask;
- ``keypoints``: :func:`~ttp.losses.keypoint_reprojection_loss` of the projected mesh;
- ``point_keypoints``: the same loss of the regressed points :math:`K u` (TTP only): a direct
  signal to the network that does not pass through the solve (off in the paper's recipe);
- ``camera``: :func:`~ttp.losses.camera_loss` against the batch's ground-truth camera
  (``"rotation"``, ``"translation"``, ``"scale"``; synthetic data only): an oracle, what an
  encoder learns of the viewpoint by direct regression in a given budget;
- ``arap``: :class:`~ttp.losses.ARAPLoss` of the reconstruction against the initial template
  (normalised by N);
- ``deformation``: :func:`~ttp.losses.deformation_loss` of the reconstruction against the
  current template (second stage only);
- ``basis_arap``: the ARAP energy of each basis mode (second stage only).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import nn

from ttp.data import camera_from_batch, flip_keypoints
from ttp.geometry import WeakPerspectiveCamera
from ttp.geometry.validation import check_tensor
from ttp.losses import (
    ARAPLoss,
    camera_flip_loss,
    camera_loss,
    chamfer_consistency_loss,
    chamfer_coverage_loss,
    cycle_loss,
    deformation_loss,
    equivariance_loss,
    keypoint_reprojection_loss,
    mask_loss,
    random_affine_matrices,
    silhouette_distance_field,
    texture_l1_loss,
    texture_ssim_loss,
    visibility_loss,
    warp_affine_ndc,
)

from .reconstruction import MeshReconstructor, Reconstruction, Renders

__all__ = [
    "TERMS",
    "EquivarianceWarps",
    "LossWeights",
    "TrainingObjective",
    "TrainingStep",
]


@dataclass(frozen=True)
class LossWeights:
    """The weight of every loss term (see the module docstring for the defaults' origin).

    A weight of 0 switches its term off (it is then not computed). ``keypoints=0`` is the
    keypoint-free setting ("nokp").

    Example:
        >>> LossWeights().keypoints, LossWeights.without_keypoints().keypoints
        (12.0, 0.0)
    """

    mask: float = 2.0
    chamfer_consistency: float = 0.5
    chamfer_coverage: float = 0.5
    cycle: float = 3.0
    arap: float = 0.25
    deformation: float = 0.4
    basis_arap: float = 0.01
    equivariance: float = 0.5
    camera_flip: float = 0.05
    visibility: float = 0.1
    texture: float = 1.0
    texture_ssim: float = 0.0
    keypoints: float = 12.0
    point_keypoints: float = 0.0
    camera: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{f.name}: expected a non-negative weight, got {value!r}")
            object.__setattr__(self, f.name, float(value))

    @classmethod
    def without_keypoints(cls, **weights: float) -> LossWeights:
        """The weights with ``keypoints=0`` and ``point_keypoints=0`` (and any others given)."""
        return cls(**{**weights, "keypoints": 0.0, "point_keypoints": 0.0})

    def as_dict(self) -> dict[str, float]:
        """The weights by term name."""
        return asdict(self)


@dataclass(frozen=True)
class EquivarianceWarps:
    """The ranges of the random affine warps of the equivariance term (TTP's defaults).

    Attributes:
        scale: the range of the isotropic scale factor.
        degrees: the largest rotation, degrees.
        translate: the largest shift, a fraction of the image size.
    """

    scale: tuple[float, float] = (0.7, 1.2)
    degrees: float = 40.0
    translate: float = 0.15

    def __post_init__(self) -> None:
        low, high = self.scale
        if not 0 < low <= high:
            raise ValueError(f"scale: expected (low, high) with 0 < low <= high, got {self.scale}")
        if not self.degrees >= 0:
            raise ValueError(f"degrees: expected a non-negative angle, got {self.degrees!r}")
        if not 0 <= self.translate <= 1:
            raise ValueError(f"translate: expected a fraction in [0, 1], got {self.translate!r}")
        object.__setattr__(self, "scale", (float(low), float(high)))


def _ground_truth_camera(batch: dict[str, torch.Tensor]) -> WeakPerspectiveCamera:
    missing = [k for k in ("rotation", "translation", "scale") if k not in batch]
    if missing:
        raise ValueError(f"batch: the camera term needs the ground-truth camera, missing {missing}")
    return camera_from_batch(batch)


def _concat_cameras(a: WeakPerspectiveCamera, b: WeakPerspectiveCamera) -> WeakPerspectiveCamera:
    return WeakPerspectiveCamera(
        torch.cat((a.rotation, b.rotation)),
        torch.cat((a.translation, b.translation)),
        torch.cat((a.scale, b.scale)),
        check=False,
    )


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    """(B, C, H, W) to (B, C, size, size) by area averaging (identity at the same size)."""
    if x.shape[-2:] == (size, size):
        return x
    return F.interpolate(x, size=(size, size), mode="area")


#: The terms in the order they are computed and summed (the paper's terms, then the two
#: diagnostics of this library); each is :meth:`TrainingObjective.<name>_term`.
TERMS = (
    "mask",
    "chamfer_consistency",
    "chamfer_coverage",
    "cycle",
    "visibility",
    "equivariance",
    "camera",
    "camera_flip",
    "texture",
    "texture_ssim",
    "keypoints",
    "point_keypoints",
    "arap",
    "deformation",
    "basis_arap",
)


@dataclass(frozen=True)
class TrainingStep:
    """What the terms of one batch read: the inputs (with the flipped copies when the
    ``camera_flip`` term is on), the reconstruction and its renders.

    Attributes:
        batch: the batch as given.
        image: (B', 3, H, W) images, B' = 2B with the flipped copies, else B.
        mask: (B', H, W) masks.
        mask_render: (B', S, S) masks at the render size S.
        field: (B', H, W) distance fields of the masks, or None (computed when needed).
        keypoints: (B', P, 2) keypoints, or None (no keypoint term wants them).
        keypoint_visibility: (B', P) or None.
        batch_size: B, before the flipped copies.
        flipped: the second half of the batch is the flipped copies.
        size: the render size S.
        deform: the second stage.
        warps: the equivariance warps given, or None.
        recon: the model's :class:`~ttp.models.Reconstruction` of ``image``.
        renders: its :class:`~ttp.models.Renders`.
    """

    batch: dict[str, torch.Tensor]
    image: torch.Tensor
    mask: torch.Tensor
    mask_render: torch.Tensor
    field: torch.Tensor | None
    keypoints: torch.Tensor | None
    keypoint_visibility: torch.Tensor | None
    batch_size: int
    flipped: bool
    size: int
    deform: bool
    warps: torch.Tensor | None
    recon: Reconstruction
    renders: Renders

    @cached_property
    def texture_pairs(self) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """(render, image, mask) of the texture and of the mirrored texture, at the render
        size: what both texture terms compare (computed once per step)."""
        image = _resize(self.image, self.size)
        return [
            (self.renders.texture, image, self.mask_render),
            (self.renders.mirrored_texture, image.flip(-1), self.mask_render.flip(-1)),
        ]


class TrainingObjective(nn.Module):
    r"""The weighted sum of the loss terms for one batch (see the module docstring).

    Args:
        model: a :class:`~ttp.models.MeshReconstructor` (TTP or CMR).
        weights: the :class:`LossWeights`.
        keypoint_matrix: (P, N) the template's keypoint matrix (for the keypoint term).
        keypoint_flip: (P,) int64, the keypoints' horizontal-flip permutation (for the
            keypoint term of the flipped copies).
        render_size: the size of the renders (silhouette, textures, visibility z-buffer) and
            of the masks they are compared with; None for the image width.
        sigma: the silhouette sharpness; None for
            :func:`~ttp.models.silhouette_sigma` of the render size.
        chunk_size: mask pixels per chunk of the coverage term's nearest-point search.
        cull_backfaces: leave the back faces out of the training silhouette (half the cost;
            see :func:`~ttp.models.render_reconstruction`).

    Example:
        >>> import trimesh
        >>> from ttp.models.encoder import ResNet18Encoder
        >>> from ttp.models.ttp_model import TTP
        >>> sphere = trimesh.creation.icosphere(subdivisions=1)
        >>> _ = torch.manual_seed(0)
        >>> model = TTP(torch.as_tensor(sphere.vertices, dtype=torch.float32),
        ...             torch.as_tensor(sphere.faces), num_basis=2,
        ...             encoder=ResNet18Encoder(width=4))
        >>> objective = TrainingObjective(model, LossWeights(keypoints=0.0))
        >>> batch = {"image": torch.rand(2, 3, 32, 32), "mask": torch.ones(2, 32, 32)}
        >>> total, terms = objective(batch)
        >>> sorted(terms)[:3], total.dim()
        (['arap', 'basis_arap', 'camera_flip'], 0)
    """

    def __init__(
        self,
        model: MeshReconstructor,
        weights: LossWeights | None = None,
        *,
        keypoint_matrix: torch.Tensor | None = None,
        keypoint_flip: torch.Tensor | None = None,
        render_size: int | None = None,
        sigma: float | None = None,
        chunk_size: int = 512,
        cull_backfaces: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(model, MeshReconstructor):
            raise TypeError(f"model: expected a MeshReconstructor, got {type(model).__name__}")
        self.model = model
        self.weights = LossWeights() if weights is None else weights
        template = model.template_init
        if keypoint_matrix is not None:
            check_tensor(keypoint_matrix, "keypoint_matrix", (None, model.num_verts))
            keypoint_matrix = keypoint_matrix.to(dtype=template.dtype, device=template.device)
        self.register_buffer("keypoint_matrix", keypoint_matrix)
        if keypoint_flip is not None:
            check_tensor(keypoint_flip, "keypoint_flip", (None,), floating=False)
            keypoint_flip = keypoint_flip.to(device=template.device, dtype=torch.int64)
        self.register_buffer("keypoint_flip", keypoint_flip)
        self.arap = ARAPLoss(template, model.faces, normalize=True)
        self.render_size = render_size
        self.sigma = sigma
        self.chunk_size = chunk_size
        self.cull_backfaces = cull_backfaces

    def forward(
        self,
        batch: dict[str, torch.Tensor],
        *,
        deform: bool = True,
        warps: torch.Tensor | None = None,
        weights: LossWeights | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The total loss and its terms.

        Args:
            batch: ``"image"`` (B, 3, H, W) and ``"mask"`` (B, H, W), optionally
                ``"keypoints"`` (B, P, 2) NDC with ``"keypoint_visibility"`` (B, P), and
                ``"distance_field"`` (B, H, W) (the masks'
                :func:`~ttp.losses.silhouette_distance_field`, computed here when absent); on
                the model's device.
            deform: the second stage (deformation) or the first (rigid).
            warps: (B, 3, 3) NDC transforms of the equivariance term, or (2B, 3, 3) with the
                flipped copies; None draws them from torch's global generator.
            weights: the weights of this call; None for the objective's own.

        Returns:
            ``(total, terms)``: the () weighted sum and the () unweighted value of every
            active term, by name, plus ``"converged"``, the fraction of solves that converged
            (a diagnostic, not a loss).
        """
        w = self.weights if weights is None else weights
        step = self.reconstruct(batch, w, deform=deform, warps=warps)
        terms: dict[str, torch.Tensor] = {}
        for name in TERMS:
            if getattr(w, name) > 0:
                value = getattr(self, f"{name}_term")(step)
                if value is not None:
                    terms[name] = value
        total = sum(getattr(w, name) * value for name, value in terms.items())
        if not terms:
            total = step.image.new_zeros(())
        terms = dict(sorted(terms.items()))
        terms["converged"] = step.recon.converged.to(step.image.dtype).mean()
        return total, terms

    def reconstruct(
        self,
        batch: dict[str, torch.Tensor],
        weights: LossWeights,
        *,
        deform: bool = True,
        warps: torch.Tensor | None = None,
    ) -> TrainingStep:
        """Check the batch, add its flipped copies (when ``camera_flip`` is on), reconstruct
        and render it: what every term reads (arguments as in :meth:`forward`)."""
        w, model = weights, self.model
        image, mask = batch["image"], batch["mask"]
        batch_size = image.shape[0]
        check_tensor(mask, "mask", (batch_size, image.shape[-2], image.shape[-1]))
        mask = mask.to(image.dtype)
        field = batch.get("distance_field")
        keypoints, kp_visibility = self._keypoints(batch, w, image.dtype)
        flipped = w.camera_flip > 0
        if flipped:
            image = torch.cat((image, image.flip(-1)))
            mask = torch.cat((mask, mask.flip(-1)))
            if field is not None:
                field = torch.cat((field, field.flip(-1)))
            if keypoints is not None:
                keypoints, kp_visibility = self._with_flipped_keypoints(keypoints, kp_visibility)
        size = image.shape[-1] if self.render_size is None else self.render_size
        recon = model(image, deform=deform)
        need_texture = w.texture > 0 or w.texture_ssim > 0
        renders = model.render(
            recon,
            image,
            size=size,
            sigma=self.sigma,
            silhouette=w.mask > 0,
            texture=need_texture or (w.visibility > 0 and model.regresses_points),
            mirrored=need_texture,
            cull_backfaces=self.cull_backfaces,
        )
        mask_r = _resize(mask[:, None], size)[:, 0]
        return TrainingStep(
            batch, image, mask, mask_r, field, keypoints, kp_visibility, batch_size, flipped,
            size, deform, warps, recon, renders,
        )  # fmt: skip

    def _keypoints(
        self, batch: dict[str, torch.Tensor], w: LossWeights, dtype: torch.dtype
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The batch's keypoints and visibilities when a keypoint term wants them."""
        wanted = w.keypoints > 0 or (w.point_keypoints > 0 and self.model.regresses_points)
        keypoints = batch.get("keypoints") if wanted else None
        if keypoints is None:
            return None, None
        if self.keypoint_matrix is None:
            raise ValueError("keypoint_matrix: the keypoint term needs the template's matrix")
        visibility = batch.get("keypoint_visibility")
        return keypoints.to(dtype), None if visibility is None else visibility.to(dtype)

    def _with_flipped_keypoints(
        self, keypoints: torch.Tensor, visibility: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.keypoint_flip is None:
            raise ValueError(
                "keypoint_flip: the flipped copies of the keypoint term need the keypoints' "
                "flip permutation"
            )
        if visibility is None:
            visibility = keypoints.new_ones(keypoints.shape[:2])
        mirrored, mirrored_visibility = flip_keypoints(keypoints, visibility, self.keypoint_flip)
        return torch.cat((keypoints, mirrored)), torch.cat((visibility, mirrored_visibility))

    # One method per term, in the order of TERMS; each returns None where its inputs are absent.

    def mask_term(self, step: TrainingStep) -> torch.Tensor:
        """:func:`~ttp.losses.mask_loss` of the soft silhouette against the mask."""
        return mask_loss(step.renders.silhouette, step.mask_render)

    def chamfer_consistency_term(self, step: TrainingStep) -> torch.Tensor:
        """The image points inside the mask (:func:`~ttp.losses.chamfer_consistency_loss`)."""
        field = step.field
        if field is None:
            field = silhouette_distance_field(step.mask)
        return chamfer_consistency_loss(step.recon.points2d, field.to(step.image.dtype))

    def chamfer_coverage_term(self, step: TrainingStep) -> torch.Tensor:
        """The mask covered by the image points (:func:`~ttp.losses.chamfer_coverage_loss`)."""
        return chamfer_coverage_loss(
            step.recon.points2d, step.mask_render, chunk_size=self.chunk_size
        )

    def cycle_term(self, step: TrainingStep) -> torch.Tensor | None:
        """The regressed points against the detached projection (TTP only)."""
        if not self.model.regresses_points:
            return None
        return cycle_loss(step.recon.points2d, step.recon.projected.detach())

    def visibility_term(self, step: TrainingStep) -> torch.Tensor | None:
        """The regressed visibilities against the z-buffer's (TTP only)."""
        if not self.model.regresses_points:
            return None
        target = step.renders.visible.to(step.image.dtype)
        return visibility_loss(step.recon.visibility, target)

    def equivariance_term(self, step: TrainingStep) -> torch.Tensor:
        """The image points of warped images against the warped (detached) image points."""
        image, warps = step.image, step.warps
        if warps is None:
            warps = random_affine_matrices(
                image.shape[0], image.shape[-2], image.shape[-1], dtype=image.dtype,
                device=image.device,
            )  # fmt: skip
        check_tensor(warps, "warps", (image.shape[0], 3, 3))
        warped = warp_affine_ndc(image, warps.to(image.dtype), padding_mode="border")
        points_warped = self.model.image_points(warped, deform=step.deform)
        return equivariance_loss(points_warped, step.recon.points2d.detach(), warps)

    def camera_term(self, step: TrainingStep) -> torch.Tensor:
        """The solved camera against the batch's ground-truth one (an oracle)."""
        target = _ground_truth_camera(step.batch)
        if step.flipped:
            target = _concat_cameras(target, target.mirror())
        return camera_loss(step.recon.camera, target)

    def camera_flip_term(self, step: TrainingStep) -> torch.Tensor:
        """The cameras of the flipped copies tied to the mirrored cameras of the originals."""
        rotation, b = step.recon.camera.rotation, step.batch_size
        return camera_flip_loss(rotation[b:], rotation[:b])

    def texture_term(self, step: TrainingStep) -> torch.Tensor:
        """L1 of the texture render and of the mirrored one, half each, on the mask."""
        return sum(0.5 * texture_l1_loss(r, x, m) for r, x, m in step.texture_pairs)

    def texture_ssim_term(self, step: TrainingStep) -> torch.Tensor:
        """The SSIM version of :meth:`texture_term`."""
        return sum(0.5 * texture_ssim_loss(r, x, m) for r, x, m in step.texture_pairs)

    def keypoints_term(self, step: TrainingStep) -> torch.Tensor | None:
        """The keypoints of the projected mesh against the annotations."""
        if step.keypoints is None:
            return None
        return keypoint_reprojection_loss(
            step.recon.projected, step.keypoints, self.keypoint_matrix, step.keypoint_visibility
        )

    def point_keypoints_term(self, step: TrainingStep) -> torch.Tensor | None:
        """The keypoints of the regressed points against the annotations (TTP only)."""
        if step.keypoints is None or not self.model.regresses_points:
            return None
        return keypoint_reprojection_loss(
            step.recon.points2d, step.keypoints, self.keypoint_matrix, step.keypoint_visibility
        )

    def arap_term(self, step: TrainingStep) -> torch.Tensor | None:
        """ARAP of the reconstruction against the initial template (while anything bends)."""
        if not (step.deform or isinstance(self.model.template, nn.Parameter)):
            return None
        return self.arap(step.recon.vertices)

    def deformation_term(self, step: TrainingStep) -> torch.Tensor | None:
        """The reconstruction against the current template (second stage only)."""
        if not step.deform:
            return None
        return deformation_loss(step.recon.vertices, self.model.template)

    def basis_arap_term(self, step: TrainingStep) -> torch.Tensor | None:
        """The ARAP energy of every basis mode (second stage only)."""
        basis = getattr(self.model, "basis", None)
        if not step.deform or basis is None:
            return None
        return self.arap.basis_loss(basis)
