r"""Evaluation of a reconstructor on a test split, with the field's protocols.

:func:`evaluate` returns, for a :class:`~ttp.models.TTP` or :class:`~ttp.models.CMRBaseline`
and a dataset with ground truth (``ttp.data.SyntheticCategory``):

- ``"mask_iou"``: the CUB protocol of TTP, :func:`~ttp.metrics.mask_iou` of the
  unthresholded soft silhouette and the mask, averaged over the images. The silhouette is
  rendered at the mask's size with TTP's evaluation sharpness, :data:`EVAL_SIGMA` (its
  ``benchmark/evaluate.py`` renders through ``nnutils/nmr.py``: PyTorch3D's
  ``SoftSilhouetteShader`` with ``BlendParams(sigma=1e-4)``), a sharpness in squared NDC
  units, so the soft edge is the same fraction of the image at every resolution;
- ``"pck_0.1"``, ``"pck_0.15"``: CMR's keypoint PCK (:func:`~ttp.metrics.keypoint_pck`) of
  the projected template keypoints (``keypoint_matrix @ projected``), each error divided by
  ``max(bbox width, bbox height)``, macro-averaged over the keypoints of the whole split;
- ``"rotation_error_deg"``, ``"rotation_error_median_deg"``: the mean and the median geodesic
  angle (:func:`~ttp.metrics.rotation_error`) between the predicted and the ground-truth camera
  rotations, degrees;
- ``"vertex_error"``: the mean vertex distance to the ground truth after the best similarity
  alignment (:func:`~ttp.metrics.aligned_vertex_error`), in units of the template's RMS
  radius (1 for a normalised template).

A metric whose ground truth the dataset does not carry (keypoints, ``"rotation"``,
``"vertices"``) is left out of the result. :func:`per_image_metrics` gives the per-image values
behind them (for histograms), :func:`summarize` turns those into the metrics.
"""

from __future__ import annotations

import torch

from ttp.geometry.validation import check_tensor
from ttp.metrics import aligned_vertex_error, keypoint_pck, mask_iou, rotation_error

from ._runtime import load_samples, mask_pixel_extent
from .reconstruction import MeshReconstructor, _check_sigma

__all__ = [
    "EVAL_SIGMA",
    "METRICS",
    "evaluate",
    "per_image_metrics",
    "shape_error_sources",
    "summarize",
]

#: the soft silhouette's sharpness in the mask IoU protocol (squared NDC units): TTP's
#: evaluation, ``BlendParams(sigma=1e-4)``. The renders' default,
#: :func:`~ttp.models.silhouette_sigma` (0.4 squared pixels), equals it at 128 px and is four
#: times softer at 64 px, which raises the IoU of an imperfect silhouette and lowers that of
#: a perfect one; :meth:`~ttp.models.TrainConfig.quick` trains at this sharpness.
EVAL_SIGMA = 1e-4

#: the metrics of :func:`evaluate`, in order
METRICS = (
    "mask_iou",
    "pck_0.1",
    "pck_0.15",
    "rotation_error_deg",
    "rotation_error_median_deg",
    "vertex_error",
)
PCK_THRESHOLDS = (0.1, 0.15)


def _bbox_size(batch: dict[str, torch.Tensor], mask: torch.Tensor) -> torch.Tensor:
    """(B,) ``max(width, height)`` of ``batch["bbox"]`` (NDC ``x_min, y_min, x_max, y_max``),
    or of the mask's pixel extent (NDC) without a box."""
    bbox = batch.get("bbox")
    if bbox is None:
        height, width = mask.shape[-2:]
        row0, row1, col0, col1 = mask_pixel_extent(mask)
        h = (row1 - row0 + 1) * 2
        w = (col1 - col0 + 1) * 2
        return torch.maximum(w / width, h / height).clamp(min=2.0 / max(height, width))
    check_tensor(bbox, "bbox", (mask.shape[0], 4))
    return torch.maximum(bbox[:, 2] - bbox[:, 0], bbox[:, 3] - bbox[:, 1])


def evaluate(
    model: MeshReconstructor,
    dataset: object,
    *,
    keypoint_matrix: torch.Tensor | None = None,
    batch_size: int = 64,
    solver: torch.nn.Module | None = None,
    unit: float | None = None,
    sigma: float | None = EVAL_SIGMA,
    device: torch.device | str | None = None,
) -> dict[str, float]:
    r"""The test metrics of a reconstructor (see the module docstring).

    The model runs in evaluation mode (BatchNorm with running statistics) with the
    deformation on, without gradients; its training mode is restored afterwards.

    Args:
        model: a :class:`~ttp.models.TTP` or :class:`~ttp.models.CMRBaseline`.
        dataset: samples with ``"image"``, ``"mask"`` and, for the other metrics,
            ``"keypoints"``, ``"keypoint_visibility"``, ``"bbox"`` (or the box of the mask),
            ``"rotation"`` (3, 3) and ``"vertices"`` (N, 3); a ``batch(indices)`` method is
            used when present.
        keypoint_matrix: (P, N) the template's keypoint matrix (for PCK).
        batch_size: images per forward pass.
        solver: a solver to use instead of the model's for this evaluation (TTP only), e.g.
            ``PoseDeformSolver(method="alternate", n_iters=2)`` for the test-time iteration
            ablation.
        unit: the unit of the vertex error; None for the RMS radius of the model's initial
            template.
        sigma: the sharpness of the silhouette of the mask IoU, squared NDC units;
            :data:`EVAL_SIGMA` (TTP's protocol) by default; None for
            :func:`~ttp.models.silhouette_sigma` of the image size (0.4 squared pixels).
        device: where to run; None for the model's device.

    Returns:
        The metrics by name, a subset of ``METRICS`` in that order.

    Raises:
        ValueError: ``solver`` given for a model without one.

    Example:
        >>> import trimesh
        >>> from ttp.models.encoder import ResNet18Encoder
        >>> from ttp.models.ttp_model import TTP
        >>> sphere = trimesh.creation.icosphere(subdivisions=1)
        >>> verts = torch.as_tensor(sphere.vertices, dtype=torch.float32)
        >>> _ = torch.manual_seed(0)
        >>> model = TTP(verts, torch.as_tensor(sphere.faces), num_basis=2,
        ...             encoder=ResNet18Encoder(width=4))
        >>> data = [{"image": torch.rand(3, 16, 16), "mask": torch.ones(16, 16),
        ...          "rotation": torch.eye(3), "vertices": verts}] * 3
        >>> sorted(evaluate(model, data, batch_size=2))
        ['mask_iou', 'rotation_error_deg', 'rotation_error_median_deg', 'vertex_error']
    """
    values = per_image_metrics(
        model,
        dataset,
        keypoint_matrix=keypoint_matrix,
        batch_size=batch_size,
        solver=solver,
        unit=unit,
        sigma=sigma,
        device=device,
    )
    return summarize(values)


@torch.no_grad()
def per_image_metrics(
    model: MeshReconstructor,
    dataset: object,
    *,
    keypoint_matrix: torch.Tensor | None = None,
    batch_size: int = 64,
    solver: torch.nn.Module | None = None,
    unit: float | None = None,
    sigma: float | None = EVAL_SIGMA,
    device: torch.device | str | None = None,
) -> dict[str, torch.Tensor]:
    """The per-image values behind :func:`evaluate`, float64 on the CPU.

    Args:
        model, dataset, keypoint_matrix, batch_size, solver, unit, sigma, device: as for
            :func:`evaluate`.

    Returns:
        ``"mask_iou"``, ``"rotation_error_deg"`` and ``"vertex_error"`` as (M,) tensors over
        the M images (those the dataset has the ground truth of), and for PCK the keypoints
        ``"kp_pred"``, ``"kp_true"`` (M, P, 2), their visibilities ``"kp_vis"`` (M, P) and
        normalisers ``"kp_norm"`` (M,).
    """
    if not isinstance(model, MeshReconstructor):
        raise TypeError(f"model: expected a TTP or CMRBaseline, got {type(model).__name__}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int, got {batch_size!r}")
    if solver is not None and not hasattr(model, "solver"):
        raise ValueError(f"solver: {type(model).__name__} has no solver to replace")
    _check_sigma(sigma)
    device = model.template_init.device if device is None else torch.device(device)
    dtype = model.template_init.dtype
    if keypoint_matrix is not None:
        check_tensor(keypoint_matrix, "keypoint_matrix", (None, model.num_verts))
        keypoint_matrix = keypoint_matrix.to(device=device, dtype=dtype)
    if unit is None:
        template = model.template_init
        unit = float(template.square().sum(-1).mean().sqrt())
    training = model.training
    original_solver = getattr(model, "solver", None)
    model.to(device).eval()
    if solver is not None:
        model.solver = solver
    collected: dict[str, list[torch.Tensor]] = {}

    def keep(name: str, value: torch.Tensor) -> None:
        collected.setdefault(name, []).append(value.detach().to("cpu", torch.float64))

    try:
        for start in range(0, len(dataset), batch_size):
            indices = list(range(start, min(start + batch_size, len(dataset))))
            batch = {
                k: v.to(device=device, dtype=dtype if v.is_floating_point() else None)
                for k, v in load_samples(dataset, indices).items()
                if isinstance(v, torch.Tensor)
            }
            image, mask = batch["image"], batch["mask"]
            recon = model(image)
            renders = model.render(
                recon, size=image.shape[-1], sigma=sigma, texture=False, mirrored=False
            )
            keep("mask_iou", mask_iou(renders.silhouette, mask, reduction="none"))
            if keypoint_matrix is not None and "keypoints" in batch:
                keep("kp_pred", torch.einsum("pn,bnd->bpd", keypoint_matrix, recon.projected))
                keep("kp_true", batch["keypoints"])
                visibility = batch.get("keypoint_visibility")
                if visibility is None:
                    visibility = batch["keypoints"].new_ones(batch["keypoints"].shape[:2])
                keep("kp_vis", visibility.to(dtype))
                keep("kp_norm", _bbox_size(batch, mask))
            if "rotation" in batch:
                keep("rotation_error_deg", rotation_error(recon.camera.rotation, batch["rotation"]))
            if "vertices" in batch:
                keep("vertex_error", aligned_vertex_error(recon.vertices, batch["vertices"], unit))
    finally:
        if solver is not None:
            model.solver = original_solver
        model.train(training)
    return {name: torch.cat(values) for name, values in collected.items()}


def summarize(values: dict[str, torch.Tensor]) -> dict[str, float]:
    """The metrics of :func:`evaluate` from the per-image values of :func:`per_image_metrics`.

    Args:
        values: what :func:`per_image_metrics` returned (or a subset of the images of it).

    Returns:
        The metrics by name, as :func:`evaluate` gives them. The median is torch's (the lower
        of the two middle values for an even number of images).

    Raises:
        ValueError: ``values`` without ``"mask_iou"``.
    """
    if not isinstance(values, dict) or "mask_iou" not in values:
        raise ValueError("values: expected the dict of per_image_metrics, with 'mask_iou'")
    result = {"mask_iou": float(values["mask_iou"].mean())}
    if "kp_pred" in values:
        pck = keypoint_pck(
            values["kp_pred"],
            values["kp_true"],
            values["kp_vis"],
            values["kp_norm"],
            PCK_THRESHOLDS,
        )
        for threshold, value in zip(PCK_THRESHOLDS, pck.tolist(), strict=True):
            result[f"pck_{threshold}"] = value
    if "rotation_error_deg" in values:
        errors = values["rotation_error_deg"]
        result["rotation_error_deg"] = float(errors.mean())
        result["rotation_error_median_deg"] = float(errors.median())
    if "vertex_error" in values:
        result["vertex_error"] = float(values["vertex_error"].mean())
    return result


@torch.no_grad()
def shape_error_sources(
    model: MeshReconstructor,
    dataset: object,
    true_modes: torch.Tensor,
    initial_template: torch.Tensor,
) -> dict[str, float]:
    """Where a point-regressing model's shape error comes from, on data with ground truth.

    The model's own solver, with its learned basis or with the generator's true modes, on its
    regressed points or on the exact projections of the true shapes (the visible vertices),
    and the templates undeformed; each the mean aligned vertex error
    (:func:`~ttp.metrics.aligned_vertex_error`, in units of the initial template's RMS
    radius). A learned basis that cannot express the true bends shows as "learned basis,
    exact projections" near the undeformed template; points too inaccurate to carry them as
    "true modes, regressed points" at or above it.

    Args:
        model: a :class:`~ttp.models.TTP` (it regresses points and has a ``solver`` and a
            ``basis``).
        dataset: samples with ``"image"``, ``"vertices"``, ``"vertex_visibility"`` and the
            ground-truth camera (``ttp.data.SyntheticCategory``), evaluated as one batch.
        true_modes: (K', N, 3) the generator's deformation modes.
        initial_template: (N, 3) the template the model started from.

    Returns:
        The six errors by name (see the keys).
    """
    from ttp.data import camera_from_batch

    if not getattr(model, "regresses_points", False):
        raise TypeError("model: expected a model that regresses points (TTP)")
    batch = load_samples(dataset, list(range(len(dataset))))
    like = model.template
    batch = {
        k: v.to(device=like.device, dtype=like.dtype if v.is_floating_point() else v.dtype)
        for k, v in batch.items()
    }
    initial_template = initial_template.to(like)
    true_modes = true_modes.to(like)
    truth = batch["vertices"]
    unit = float(initial_template.square().sum(-1).mean().sqrt())
    points, visibility = model.regress(batch["image"])
    exact = camera_from_batch(batch).project(truth)
    seen = batch["vertex_visibility"].to(exact.dtype)

    def error(verts: torch.Tensor) -> float:
        return float(aligned_vertex_error(verts, truth, unit).mean())

    def solved(basis, template, pts, weights) -> float:
        return error(model.solver(pts, template, basis, weights).vertices)

    return {
        "initial template, undeformed": error(initial_template.expand_as(truth).contiguous()),
        "learned template, undeformed": error(model.template.expand_as(truth).contiguous()),
        "learned basis, regressed points (the model)": solved(
            model.basis, model.template, points, visibility
        ),
        "learned basis, exact projections": solved(model.basis, model.template, exact, seen),
        "true modes, regressed points": solved(true_modes, initial_template, points, visibility),
        "true modes, exact projections": solved(true_modes, initial_template, exact, seen),
    }
