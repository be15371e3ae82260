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

import torch
import torch.nn.functional as F
from torch import nn

from ttp.data import camera_from_batch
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

from .reconstruction import MeshReconstructor

__all__ = [
    "EquivarianceWarps",
    "LossWeights",
    "TrainingObjective",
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


def _flip_keypoints(
    keypoints: torch.Tensor, visibility: torch.Tensor, keypoint_flip: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints of horizontally flipped images: x negated, re-indexed by the flip permutation."""
    flip = keypoint_flip.to(keypoints.device)
    mirrored = keypoints[:, flip] * keypoints.new_tensor([-1.0, 1.0])
    return mirrored, visibility[:, flip]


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
    )


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    """(B, C, H, W) to (B, C, size, size) by area averaging (identity at the same size)."""
    if x.shape[-2:] == (size, size):
        return x
    return F.interpolate(x, size=(size, size), mode="area")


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
        model = self.model
        image, mask = batch["image"], batch["mask"]
        batch_size = image.shape[0]
        check_tensor(mask, "mask", (batch_size, image.shape[-2], image.shape[-1]))
        mask = mask.to(image.dtype)
        field = batch.get("distance_field")
        wants_keypoints = w.keypoints > 0 or (w.point_keypoints > 0 and model.regresses_points)
        keypoints = batch.get("keypoints") if wants_keypoints else None
        kp_visibility = None
        if keypoints is not None:
            if self.keypoint_matrix is None:
                raise ValueError("keypoint_matrix: the keypoint term needs the template's matrix")
            kp_visibility = batch.get("keypoint_visibility")
            if kp_visibility is not None:
                kp_visibility = kp_visibility.to(image.dtype)
        flip = w.camera_flip > 0
        if flip:
            image = torch.cat((image, image.flip(-1)))
            mask = torch.cat((mask, mask.flip(-1)))
            if field is not None:
                field = torch.cat((field, field.flip(-1)))
            if keypoints is not None:
                if self.keypoint_flip is None:
                    raise ValueError(
                        "keypoint_flip: the flipped copies of the keypoint term need the "
                        "keypoints' flip permutation"
                    )
                if kp_visibility is None:
                    kp_visibility = keypoints.new_ones(keypoints.shape[:2])
                kp_flipped, vis_flipped = _flip_keypoints(
                    keypoints, kp_visibility, self.keypoint_flip
                )
                keypoints = torch.cat((keypoints, kp_flipped))
                kp_visibility = torch.cat((kp_visibility, vis_flipped))
        size = image.shape[-1] if self.render_size is None else self.render_size

        recon = model(image, deform=deform)
        need_texture = w.texture > 0 or w.texture_ssim > 0
        need_visible = w.visibility > 0 and model.regresses_points
        renders = model.render(
            recon,
            image,
            size=size,
            sigma=self.sigma,
            silhouette=w.mask > 0,
            texture=need_texture or need_visible,
            mirrored=need_texture,
            cull_backfaces=self.cull_backfaces,
        )
        mask_r = _resize(mask[:, None], size)[:, 0]
        terms: dict[str, torch.Tensor] = {}
        if w.mask > 0:
            terms["mask"] = mask_loss(renders.silhouette, mask_r)
        points = recon.points2d
        if w.chamfer_consistency > 0:
            if field is None:
                field = silhouette_distance_field(mask)
            terms["chamfer_consistency"] = chamfer_consistency_loss(points, field.to(image.dtype))
        if w.chamfer_coverage > 0:
            terms["chamfer_coverage"] = chamfer_coverage_loss(
                points, mask_r, chunk_size=self.chunk_size
            )
        if model.regresses_points and w.cycle > 0:
            terms["cycle"] = cycle_loss(points, recon.projected.detach())
        if need_visible:
            terms["visibility"] = visibility_loss(recon.visibility, renders.visible.to(image.dtype))
        if w.equivariance > 0:
            if warps is None:
                warps = random_affine_matrices(
                    image.shape[0],
                    image.shape[-2],
                    image.shape[-1],
                    dtype=image.dtype,
                    device=image.device,
                )
            check_tensor(warps, "warps", (image.shape[0], 3, 3))
            warped = warp_affine_ndc(image, warps.to(image.dtype), padding_mode="border")
            points_warped = model.image_points(warped, deform=deform)
            terms["equivariance"] = equivariance_loss(points_warped, points.detach(), warps)
        if w.camera > 0:
            target = _ground_truth_camera(batch)
            if flip:
                target = _concat_cameras(target, target.mirror())
            terms["camera"] = camera_loss(recon.camera, target)
        if flip:
            rotation = recon.camera.rotation
            terms["camera_flip"] = camera_flip_loss(rotation[batch_size:], rotation[:batch_size])
        if need_texture:
            image_r = _resize(image, size)
            pairs = [(renders.texture, image_r, mask_r)]
            pairs.append((renders.mirrored_texture, image_r.flip(-1), mask_r.flip(-1)))
            if w.texture > 0:
                terms["texture"] = sum(0.5 * texture_l1_loss(r, x, m) for r, x, m in pairs)
            if w.texture_ssim > 0:
                terms["texture_ssim"] = sum(0.5 * texture_ssim_loss(r, x, m) for r, x, m in pairs)
        if keypoints is not None and w.keypoints > 0:
            terms["keypoints"] = keypoint_reprojection_loss(
                recon.projected, keypoints.to(image.dtype), self.keypoint_matrix, kp_visibility
            )
        if keypoints is not None and w.point_keypoints > 0 and model.regresses_points:
            terms["point_keypoints"] = keypoint_reprojection_loss(
                points, keypoints.to(image.dtype), self.keypoint_matrix, kp_visibility
            )
        learned_template = isinstance(model.template, nn.Parameter)
        if w.arap > 0 and (deform or learned_template):
            terms["arap"] = self.arap(recon.vertices)
        if deform and w.deformation > 0:
            terms["deformation"] = deformation_loss(recon.vertices, model.template)
        basis = getattr(model, "basis", None)
        if deform and w.basis_arap > 0 and basis is not None:
            terms["basis_arap"] = self.arap.basis_loss(basis)
        total = sum(getattr(w, name) * value for name, value in terms.items())
        if not terms:
            total = image.new_zeros(())
        terms = dict(sorted(terms.items()))
        terms["converged"] = recon.converged.to(image.dtype).mean()
        return total, terms
