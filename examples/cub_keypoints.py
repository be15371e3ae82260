"""A category-level 3D keypoint model of CUB birds, learned from 2D keypoints only.

Learns a template and a K-mode deformation basis of the 15 CUB-200-2011 keypoints from the
2D annotations of a train split (:func:`ttp.models.fit_shape_model`: a rigid factorisation,
then gradient descent through :class:`~ttp.solvers.PoseDeformSolver`), with the left/right
flip of every image as augmentation, and evaluates it by hide-one-keypoint reconstruction on
the test split: for every test image and every visible keypoint, that keypoint is hidden, the
camera and coefficients are solved from the other visible keypoints, and the hidden one is
projected; PCK at 0.1 and 0.15 of ``max(bbox width, height)`` (:func:`ttp.metrics.keypoint_pck`,
macro average over keypoints). Compared: K = 0 (rigid), 2, 4, 8, the CMR SfM mean shape as a
rigid model, and a 2D baseline (the mean 2D layout, similarity-aligned to the visible
keypoints). See ``docs/cub_keypoints.rst`` for the protocol, the split and the results.

Data: ``--data`` or ``TTP_SHARED_DATA`` (default ``../shared/data`` beside the repository),
``cub/part_locs.txt``, ``cub/bounding_boxes.txt``, ``cub/image_class_labels.txt``,
``cub/parts.txt`` and ``cub/cmr_sfm/anno_train.mat``. Without them (or with ``--synthetic``)
the script runs on a synthetic keypoint set drawn from a random symmetric 3D keypoint model.

Run: ``python examples/cub_keypoints.py --out results/cub_keypoints`` (full, a few hours on
2 shared cores), ``--quick`` for a subset and few iterations (well under a minute).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ttp.metrics import keypoint_pck_per_keypoint, similarity_align
from ttp.models import (
    DeformableShapeModel,
    atomic_save_figure,
    atomic_write_text,
    check_writable_directory,
    fit_shape_model,
)
from ttp.solvers import PoseDeformSolver

ROOT = Path(__file__).resolve().parents[1]
NUM_PARTS = 15
#: the horizontal-flip permutation of the 15 CUB parts (0-based; ../shared/data/README.md)
FLIP = [0, 1, 2, 3, 4, 5, 10, 11, 12, 9, 6, 7, 8, 13, 14]
#: bird "skeleton" for the figure (0-based CUB part indices)
EDGES = [
    (1, 5), (5, 4), (4, 9), (9, 0), (0, 13),  # beak, forehead, crown, nape, back, tail
    (1, 14), (14, 3), (3, 2), (2, 13),  # beak, throat, breast, belly, tail
    (6, 5), (10, 5),  # eyes
    (8, 0), (12, 0), (8, 13), (12, 13),  # wings
    (7, 2), (11, 2),  # legs
]  # fmt: skip
THRESHOLDS = (0.1, 0.15)
#: u = 2 (p - box centre) / max(w, h): the box's longer side spans [-1, 1], so the PCK
#: normaliser max(w, h) is 2 in these units
NORMALIZER = 2.0
MIN_VISIBLE = 5  # an image is evaluated if it has >= 5 visible parts (>= 4 after hiding one)
#: test-time ridge candidates, in multiples of the fit's ridge (chosen on train images)
RIDGE_FACTORS = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
VALIDATION_IMAGES = 500  # train images (not flipped) whose hide-one PCK selects the ridge
FULL_ITERATIONS = 30
QUICK_ITERATIONS = 6
QUICK_IMAGES = 160
QUICK_VALIDATION_IMAGES = 20


# ---------------------------------------------------------------------------------------------
# data


def data_root(arg: Path | None) -> Path:
    """``--data``, else ``TTP_SHARED_DATA``, else ``../shared/data`` beside the repository."""
    if arg is not None:
        return arg
    return Path(os.environ.get("TTP_SHARED_DATA", ROOT.parent / "shared" / "data"))


def load_cub(root: Path) -> dict:
    """The CUB-200-2011 keypoint annotations, ordered by image id.

    Returns a dict: ``points`` (N, 15, 2) pixels (0 where invisible), ``visible`` (N, 15)
    0/1, ``box`` (N, 4) ``x, y, w, h`` pixels, ``classes`` (N,) 1-based, ``names`` the 15
    part names, ``cmr_shape`` (15, 3) the CMR SfM mean shape ``S.T`` or None.
    """
    cub = root / "cub"
    parts = np.loadtxt(cub / "part_locs.txt")  # image_id part_id x y visible
    ids = parts[:, 0].astype(np.int64)
    n = int(ids.max())
    if parts.shape[0] != n * NUM_PARTS:
        raise ValueError(f"part_locs.txt: expected {NUM_PARTS} parts per image")
    order = np.lexsort((parts[:, 1], ids))
    parts = parts[order].reshape(n, NUM_PARTS, 5)
    boxes = np.loadtxt(cub / "bounding_boxes.txt")
    boxes = boxes[np.argsort(boxes[:, 0])]
    labels = np.loadtxt(cub / "image_class_labels.txt", dtype=np.int64)
    labels = labels[np.argsort(labels[:, 0])]
    names = [line.split(" ", 1)[1].strip() for line in (cub / "parts.txt").read_text().splitlines()]
    cmr = None
    mat = cub / "cmr_sfm" / "anno_train.mat"
    if mat.is_file():
        import scipy.io

        cmr = np.asarray(scipy.io.loadmat(mat, struct_as_record=False, squeeze_me=True)["S"]).T
    return {
        "points": parts[..., 2:4],
        "visible": parts[..., 4],
        "box": boxes[:, 1:5],
        "classes": labels[:, 1],
        "names": names,
        "cmr_shape": cmr,
        "truth_shape": None,
    }


def _symmetric(points: np.ndarray) -> np.ndarray:
    """(..., 15, 3) the flip-symmetric part: midline parts at x = 0, pairs mirrored in x."""
    mirrored = points[..., FLIP, :] * np.array([-1.0, 1.0, 1.0])
    return 0.5 * (points + mirrored)


def synthetic_cub(seed: int, images: int = 600, modes: int = 2) -> dict:
    """A CUB-like keypoint set from a random flip-symmetric 3D keypoint model.

    A random template (15 points, symmetric under :data:`FLIP` so that the flip augmentation
    is exact) and ``modes`` random symmetric modes; each image draws coefficients (std 0.15 of
    the template's RMS radius), a rotation (a uniform angle about z after tilts of std 0.4 rad
    about x and y), a scale and a translation, noise of 0.5% of the box, and drops 20% of the
    parts at random (at least 6 visible). Pixel coordinates around (200, 200); the box is the
    box of all 15 projections. Same keys as :func:`load_cub`, with ``truth_shape`` the
    template.
    """
    rng = np.random.default_rng(seed)
    template = _symmetric(rng.normal(size=(NUM_PARTS, 3)))
    template[[6, 7, 8], 0] = np.abs(template[[6, 7, 8], 0]) + 0.3
    template[[10, 11, 12], 0] = -template[[6, 7, 8], 0]
    template -= template.mean(0)
    template /= np.sqrt((template**2).sum(-1).mean())
    basis = _symmetric(rng.normal(size=(modes, NUM_PARTS, 3)))
    basis /= np.sqrt((basis**2).sum(-1).mean(-1))[:, None, None]
    coeffs = 0.15 * rng.normal(size=(images, modes))
    shapes = template + np.einsum("nk,kpd->npd", coeffs, basis)
    yaw = rng.uniform(-math.pi, math.pi, images)
    tilt = rng.normal(scale=0.4, size=(images, 2))
    rotation = []
    for a, (b, c) in zip(yaw, tilt, strict=True):
        rz = _axis_rotation(2, a) @ _axis_rotation(0, b) @ _axis_rotation(1, c)
        rotation.append(rz)
    rotation = np.stack(rotation)
    scale = rng.uniform(60.0, 140.0, images)
    translation = rng.uniform(150.0, 250.0, (images, 2))
    points = scale[:, None, None] * np.einsum("nij,npj->npi", rotation[:, :2], shapes)
    points += translation[:, None]
    lo, hi = points.min(1), points.max(1)
    points += 0.005 * (hi - lo).max(-1)[:, None, None] * rng.normal(size=points.shape)
    visible = (rng.uniform(size=(images, NUM_PARTS)) > 0.2).astype(np.float64)
    for i in np.nonzero(visible.sum(1) < 6)[0]:
        visible[i, rng.choice(NUM_PARTS, 6, replace=False)] = 1.0
    points = points * visible[..., None]
    return {
        "points": points,
        "visible": visible,
        "box": np.concatenate([lo, hi - lo], -1),
        "classes": np.arange(images) % 10 + 1,
        "names": [f"part {i + 1}" for i in range(NUM_PARTS)],
        "cmr_shape": None,
        "truth_shape": template,
    }


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def split_train_test(classes: np.ndarray) -> np.ndarray:
    """(N,) bool, True for test: within each class, the images in image-id order alternate
    train, test, train, ... (so about half of every species is in each split, like the
    official split, whose file is not available)."""
    test = np.zeros(len(classes), dtype=bool)
    for c in np.unique(classes):
        members = np.nonzero(classes == c)[0]  # already in image-id order
        test[members[1::2]] = True
    return test


def subset(count: int, limit: int | None) -> np.ndarray:
    """Indices of ``limit`` images spread evenly over the ``count`` (all if None)."""
    if limit is None or limit >= count:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, limit).round().astype(np.int64))


def normalize_by_box(points: np.ndarray, visible: np.ndarray, box: np.ndarray) -> torch.Tensor:
    """(N, 15, 2) float64 ``2 (p - box centre) / max(w, h)`` (0 where invisible)."""
    centre = box[:, :2] + 0.5 * box[:, 2:]
    size = box[:, 2:].max(-1)
    u = 2.0 * (points - centre[:, None]) / size[:, None, None]
    return torch.as_tensor(u * visible[..., None], dtype=torch.float64)


def flip_augment(u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The images and their left/right mirrors: ``x -> -x`` and the parts permuted by FLIP."""
    mirrored = u[:, FLIP] * u.new_tensor([-1.0, 1.0])
    return torch.cat([u, mirrored]), torch.cat([v, v[:, FLIP]])


# ---------------------------------------------------------------------------------------------
# the hide-one-keypoint protocol


def hide_one_queries(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every (image, visible part) of the images with at least MIN_VISIBLE visible parts.

    Returns image indices (Q,), hidden parts (Q,) and the visibilities with the hidden part
    set to 0 (Q, 15).
    """
    eligible = v.sum(-1) >= MIN_VISIBLE
    image, part = torch.nonzero(v * eligible[:, None] > 0, as_tuple=True)
    remaining = v[image].clone()
    remaining[torch.arange(len(image)), part] = 0.0
    return image, part, remaining


def predict_hidden_3d(
    model: DeformableShapeModel,
    u: torch.Tensor,
    image: torch.Tensor,
    part: torch.Tensor,
    remaining: torch.Tensor,
    chunk: int = 8192,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q, 2) the hidden parts projected by the model solved on the remaining parts, and (Q,)
    the solver's ``converged``."""
    predicted, converged = [], []
    with torch.no_grad():
        for start in range(0, len(image), chunk):
            rows = slice(start, start + chunk)
            out = model.solve(u[image[rows]], remaining[rows])
            picked = out.projected[torch.arange(out.projected.shape[0]), part[rows]]
            predicted.append(picked)
            converged.append(out.converged)
    return torch.cat(predicted), torch.cat(converged)


class _Similarity2D(NamedTuple):
    """``y = a x' + mu_y`` on complex points, ``x' = x - mu_x`` or its conjugate (mirror)."""

    a: torch.Tensor  # (B,) complex
    mirror: torch.Tensor  # (B,) bool
    mu_x: torch.Tensor  # (B, 2)
    mu_y: torch.Tensor  # (B, 2)

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        x = torch.view_as_complex((points - self.mu_x[:, None]).contiguous())
        x = torch.where(self.mirror[:, None], x.conj(), x)
        return torch.view_as_real(self.a[:, None] * x) + self.mu_y[:, None]


def _similarity_2d(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, mirror: bool
) -> _Similarity2D:
    """The 2D similarity best mapping ``source`` (B, N, 2) onto ``target`` (B, N, 2) with
    weights (B, N), in closed form on complex numbers (``a`` the weighted least-squares ratio
    of the centred points); with ``mirror``, also the best mirrored one (``x`` conjugated), and
    the better of the two."""
    tiny = torch.finfo(weights.dtype).tiny
    total = weights.sum(-1, keepdim=True).clamp(min=tiny)
    mu_x = (weights[..., None] * source).sum(1) / total
    mu_y = (weights[..., None] * target).sum(1) / total
    x = torch.view_as_complex((source - mu_x[:, None]).contiguous())
    y = torch.view_as_complex((target - mu_y[:, None]).contiguous())
    den = (weights * x.abs() ** 2).sum(-1).clamp(min=tiny)
    direct = (weights * x.conj() * y).sum(-1)  # residual sum w|y|^2 - |direct|^2 / den
    mirrored = (weights * x * y).sum(-1)
    use = (mirrored.abs() > direct.abs()) & mirror
    return _Similarity2D(torch.where(use, mirrored, direct) / den, use, mu_x, mu_y)


def mean_layout_2d(u: torch.Tensor, v: torch.Tensor, iterations: int = 30) -> torch.Tensor:
    """(15, 2) the mean 2D layout of the parts by generalised Procrustes with missing parts:
    alternately align every image's visible parts to the mean by a 2D similarity (mirrors
    allowed: birds face left or right) and average each part over the images where it is
    visible; zero mean, unit RMS radius."""
    mean = (u * v[..., None]).sum(0) / v.sum(0)[:, None]
    for _ in range(iterations):
        mean = mean - mean.mean(0)
        mean = mean / mean.square().sum(-1).mean().sqrt()
        aligned = _similarity_2d(u, mean.expand_as(u), v, mirror=True).apply(u)
        mean = (aligned * v[..., None]).sum(0) / v.sum(0)[:, None]
    mean = mean - mean.mean(0)
    return mean / mean.square().sum(-1).mean().sqrt()


def predict_hidden_2d(
    layout: torch.Tensor,
    u: torch.Tensor,
    image: torch.Tensor,
    part: torch.Tensor,
    remaining: torch.Tensor,
) -> torch.Tensor:
    """(Q, 2) the hidden parts of the mean layout, similarity-aligned (mirrors allowed) to the
    remaining parts."""
    source = layout.expand(len(image), -1, -1)
    moved = _similarity_2d(source, u[image], remaining, mirror=True).apply(source)
    return moved[torch.arange(len(image)), part]


def hide_one_pck(
    predicted: torch.Tensor, u: torch.Tensor, image: torch.Tensor, part: torch.Tensor
) -> torch.Tensor:
    """(T, 15) per-part PCK of the hidden-part predictions: every query is an instance with a
    single visible part (the hidden one), so :func:`~ttp.metrics.keypoint_pck_per_keypoint`
    gives, per part, the fraction of its hidden instances within each threshold."""
    q = len(image)
    rows = torch.arange(q)
    points = u.new_zeros(q, NUM_PARTS, 2)
    target = u.new_zeros(q, NUM_PARTS, 2)
    points[rows, part] = predicted
    target[rows, part] = u[image, part]
    visibility = torch.zeros(q, NUM_PARTS, dtype=torch.bool)
    visibility[rows, part] = True
    normalizer = u.new_full((q,), NORMALIZER)
    return keypoint_pck_per_keypoint(points, target, visibility, normalizer, THRESHOLDS)


def summarize(per_part: torch.Tensor, part: torch.Tensor, names: list[str]) -> dict:
    """PCK at each threshold (the macro average over parts that have queries) and per part."""
    seen = torch.bincount(part, minlength=NUM_PARTS) > 0
    macro = per_part[:, seen].mean(1)
    result = {f"pck@{t}": float(m) for t, m in zip(THRESHOLDS, macro, strict=True)}
    result["pck_per_part"] = {
        name: [round(float(x), 4) for x in per_part[:, i]] for i, name in enumerate(names)
    }
    return result


# ---------------------------------------------------------------------------------------------
# figure


def _align_to_reference(shape: torch.Tensor, reference: torch.Tensor | None) -> torch.Tensor:
    """(3, 3) the linear map (scale, rotation, and a reflection if it fits better) taking the
    template to the reference frame (identity if none); a reflection is a gauge of weak
    perspective, so either handedness explains the images equally."""
    eye = torch.eye(3, dtype=shape.dtype)
    if reference is None:
        return eye
    best, best_err = eye, math.inf
    for d in (eye, torch.diag(shape.new_tensor([-1.0, 1.0, 1.0]))):
        fit = similarity_align((shape @ d)[None], reference[None])
        err = float((fit.aligned - reference).square().sum())
        if err < best_err:
            best, best_err = fit.scale[0] * d @ fit.rotation[0].T, err
    return best


def figure(
    model: DeformableShapeModel,
    coefficient_std: torch.Tensor,
    reference: torch.Tensor | None,
    path: Path,
    modes_shown: int = 3,
) -> list[int]:
    """The template and its main modes (mean +- 2 std of the train coefficients) from the
    side, from above and from the front, in the reference's frame (x left-right, y beak to
    tail, z up for the CMR shape); returns the modes shown (by decreasing std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with torch.no_grad():
        template = model.normalized_template()
        basis = model.normalized_basis()
    ref = None
    if reference is not None:
        ref = torch.as_tensor(reference, dtype=template.dtype)
        ref = ref - ref.mean(0)
        ref = ref / ref.square().sum(-1).mean().sqrt()
    linear = _align_to_reference(template, ref)
    template = template @ linear
    basis = basis @ linear
    order = torch.argsort(coefficient_std, descending=True)[:modes_shown].tolist()
    # (title, horizontal axis, vertical axis)
    views = [("side (y, z)", 1, 2), ("above (y, x)", 1, 0), ("front (x, z)", 0, 2)]
    panels = [[("template", template.numpy(), "k")]]
    if ref is not None:
        panels[0].append(("reference", ref.numpy(), "tab:green"))
    for k in order:
        amp = 2.0 * float(coefficient_std[k])
        panels.append(
            [
                ("template", template.numpy(), "0.75"),
                (f"c = -{amp:.2f}", (template - amp * basis[k]).numpy(), "tab:blue"),
                (f"c = +{amp:.2f}", (template + amp * basis[k]).numpy(), "tab:red"),
            ]
        )
    everything = np.concatenate([pts for row in panels for _, pts, _ in row])
    low, high = everything.min(0), everything.max(0)
    pad = 0.05 * (high - low).max()
    fig, axes = plt.subplots(len(panels), 3, figsize=(10, 2.8 * len(panels)), squeeze=False)
    for row, shapes in enumerate(panels):
        for col, (title, i, j) in enumerate(views):
            ax = axes[row, col]
            for label, pts, color in shapes:
                for a, b in EDGES:
                    ax.plot(pts[[a, b], i], pts[[a, b], j], color=color, lw=1)
                ax.scatter(pts[:, i], pts[:, j], s=10, color=color, label=label)
            ax.set_xlim(low[i] - pad, high[i] + pad)
            ax.set_ylim(low[j] - pad, high[j] + pad)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            name = "template" if row == 0 else f"mode {order[row - 1] + 1}, mean +- 2 std"
            ax.set_title(f"{name}: {title}", fontsize=9)
        axes[row, 0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=90)
    plt.close(fig)
    return [k + 1 for k in order]


# ---------------------------------------------------------------------------------------------
# main


def _commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
        )
    except OSError:
        return None
    return out.stdout.strip() or None


def _table(metrics: dict) -> str:
    lines = [
        "| method | K | PCK@0.1 | PCK@0.15 | fit s | eval s | converged |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics["methods"].items():
        k = "-" if m["K"] is None else m["K"]
        conv = "-" if m.get("converged") is None else f"{m['converged']:.4f}"
        lines.append(
            f"| {name} | {k} | {m['pck@0.1']:.4f} | {m['pck@0.15']:.4f} | "
            f"{m['fit_seconds']:.1f} | {m['eval_seconds']:.1f} | {conv} |"
        )
    return "\n".join(lines)


def with_ridge(model: DeformableShapeModel, ridge: float) -> DeformableShapeModel:
    """The same template and basis, solved with another ridge weight (absolute, the solver's
    ``gamma``)."""
    solver = PoseDeformSolver(gamma=ridge, max_iters=model.solver.options.max_iters,
                              check_values=False)  # fmt: skip
    return DeformableShapeModel(model.template, model.basis, solver, model.gauge_fix)


def select_ridge(
    model: DeformableShapeModel, u: torch.Tensor, queries: tuple
) -> tuple[float, dict[str, float]]:
    """The test-time ridge weight: the one of ``RIDGE_FACTORS`` times the fit's ridge with the
    best mean hide-one PCK (over both thresholds) on the validation queries (train images).
    Returns it and the validation PCK@0.1 of every candidate."""
    fit_ridge = float(model.solver.gamma)
    if model.num_modes == 0:
        return fit_ridge, {}
    scores, pck01 = {}, {}
    for factor in RIDGE_FACTORS:
        ridge = factor * fit_ridge
        predicted, _ = predict_hidden_3d(with_ridge(model, ridge), u, *queries)
        per_part = hide_one_pck(predicted, u, *queries[:2])
        seen = torch.bincount(queries[1], minlength=NUM_PARTS) > 0
        macro = per_part[:, seen].mean(1)
        scores[ridge] = float(macro.mean())
        pck01[f"{ridge:.6g}"] = round(float(macro[0]), 4)
    return max(scores, key=scores.get), pck01


def _evaluate_3d(
    model: DeformableShapeModel, u: torch.Tensor, queries: tuple, names: list[str]
) -> dict:
    t0 = time.perf_counter()
    predicted, converged = predict_hidden_3d(model, u, *queries)
    result = summarize(hide_one_pck(predicted, u, *queries[:2]), queries[1], names)
    result["converged"] = float(converged.double().mean())
    result["eval_seconds"] = time.perf_counter() - t0
    return result


def _commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
        )
    except OSError:
        return None
    return out.stdout.strip() or None


def _spread_total(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """sum_f sum_i v_fi |u_fi - mean_f|^2 (the normaliser of fit_shape_model's loss)."""
    mean = (v[..., None] * u).sum(1) / v.sum(-1, keepdim=True)
    return (v * (u - mean[:, None]).square().sum(-1)).sum()


def _table(metrics: dict) -> str:
    lines = [
        "| method | K | PCK@0.1 | PCK@0.15 | PCK@0.1, fit ridge | PCK@0.15, fit ridge "
        "| ridge / fit ridge | fit s | eval s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics["methods"].items():
        k = "-" if m["K"] is None else m["K"]
        fit = m.get("as_fit")
        a = "-" if fit is None else f"{fit['pck@0.1']:.4f}"
        b = "-" if fit is None else f"{fit['pck@0.15']:.4f}"
        r = "-" if "ridge_over_fit_ridge" not in m else f"{m['ridge_over_fit_ridge']:g}"
        lines.append(
            f"| {name} | {k} | {m['pck@0.1']:.4f} | {m['pck@0.15']:.4f} | {a} | {b} | {r} "
            f"| {m['fit_seconds']:.1f} | {m['eval_seconds']:.1f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="the shared data directory")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "cub_keypoints")
    parser.add_argument("--quick", action="store_true", help="a subset and few iterations")
    parser.add_argument("--synthetic", action="store_true", help="use the synthetic keypoints")
    parser.add_argument("--modes", type=int, nargs="+", default=[0, 2, 4, 8])
    parser.add_argument("--iterations", type=int, default=None, help="cost evaluations per fit")
    parser.add_argument("--gamma", type=float, default=1e-3, help="dimensionless ridge weight")
    parser.add_argument("--max-images", type=int, default=None, help="use a subset of images")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    try:  # before any work
        check_writable_directory(args.out)
    except OSError as error:
        parser.error(f"--out: {error}")
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    iterations = args.iterations or (QUICK_ITERATIONS if args.quick else FULL_ITERATIONS)
    max_images = args.max_images or (QUICK_IMAGES if args.quick else None)

    # data, split, flips, queries
    root = data_root(args.data)
    has_cub = (root / "cub" / "part_locs.txt").is_file()
    if args.synthetic or not has_cub:
        if not args.synthetic:
            print(f"CUB annotations not found under {root / 'cub'}: using synthetic keypoints")
        data, source = synthetic_cub(args.seed), "synthetic"
    else:
        data, source = load_cub(root), "cub"
    names = data["names"]
    test_all = split_train_test(data["classes"])
    keep = subset(len(test_all), max_images)
    u = normalize_by_box(data["points"][keep], data["visible"][keep], data["box"][keep])
    v = torch.as_tensor(data["visible"][keep], dtype=torch.float64)
    test = torch.as_tensor(test_all[keep])
    u_train, v_train = flip_augment(u[~test], v[~test])
    u_test, v_test = u[test], v[test]
    queries = hide_one_queries(v_test)
    validation_images = QUICK_VALIDATION_IMAGES if args.quick else VALIDATION_IMAGES
    val_rows = torch.as_tensor(subset(int((~test).sum()), validation_images))
    u_val = u[~test][val_rows]
    val_queries = hide_one_queries(v[~test][val_rows])
    print(
        f"{source}: {len(keep)} images, train {int((~test).sum())} (x2 with flips), "
        f"test {int(test.sum())}, {len(queries[0])} hidden-part queries",
        flush=True,
    )

    methods: dict[str, dict] = {}
    t0 = time.perf_counter()
    layout = mean_layout_2d(u[~test], v[~test])  # mirrors come from the alignment
    fit_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    predicted = predict_hidden_2d(layout, u_test, *queries)
    methods["mean 2D layout"] = {
        "K": None,
        **summarize(hide_one_pck(predicted, u_test, *queries[:2]), queries[1], names),
        "fit_seconds": fit_seconds,
        "eval_seconds": time.perf_counter() - t0,
    }

    if data["cmr_shape"] is not None:
        shape = torch.as_tensor(data["cmr_shape"], dtype=torch.float64)
        cmr = DeformableShapeModel(shape, solver=PoseDeformSolver(check_values=False))
        methods["CMR SfM mean shape (rigid)"] = {
            "K": 0,
            **_evaluate_3d(cmr, u_test, queries, names),
            "fit_seconds": 0.0,
        }
        m = methods["CMR SfM mean shape (rigid)"]
        print(f"CMR SfM mean shape: PCK@0.1 {m['pck@0.1']:.4f}, PCK@0.15 {m['pck@0.15']:.4f} "
              f"(test {m['eval_seconds']:.0f} s)", flush=True)  # fmt: skip

    largest = None
    generator = torch.Generator().manual_seed(args.seed)
    for k in sorted(set(args.modes)):
        t0 = time.perf_counter()
        model, history = fit_shape_model(
            u_train, v_train, num_modes=k, iterations=iterations, gamma=args.gamma,
            generator=generator,
        )  # fmt: skip
        fit_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        ridge, validation = select_ridge(model, u_val, val_queries)
        select_seconds = time.perf_counter() - t0
        result = _evaluate_3d(with_ridge(model, ridge), u_test, queries, names)
        if ridge != history.gamma:
            as_fit = _evaluate_3d(model, u_test, queries, names)
            result["eval_seconds"] += as_fit["eval_seconds"]
        else:
            as_fit = result
        name = "rigid (K = 0)" if k == 0 else f"K = {k}"
        methods[name] = {
            "K": k,
            **result,
            "as_fit": {
                "ridge": history.gamma,
                "pck@0.1": as_fit["pck@0.1"],
                "pck@0.15": as_fit["pck@0.15"],
                "converged": as_fit["converged"],
            },
            "ridge": ridge,
            "ridge_over_fit_ridge": ridge / history.gamma,
            "ridge_validation_pck@0.1": validation,
            "fit_seconds": fit_seconds,
            "select_seconds": select_seconds,
            "fit_evaluations": len(history.loss),
            "fit_loss_rigid_init": float(
                history.rigid.cost.sum() / _spread_total(u_train, v_train)
            ),
            "fit_loss_first": history.loss[0],
            "fit_loss_final": history.loss[-1],
        }
        print(
            f"{name}: PCK@0.1 {result['pck@0.1']:.4f}, PCK@0.15 {result['pck@0.15']:.4f} "
            f"(fit {fit_seconds:.0f} s, ridge selection {select_seconds:.0f} s, "
            f"test {result['eval_seconds']:.0f} s)",
            flush=True,
        )
        largest = model

    figures = {}
    if largest is not None:
        with torch.no_grad():
            rows = torch.as_tensor(subset(len(u_train), 2000))
            if largest.num_modes:
                std = largest.solve(u_train[rows], v_train[rows]).coefficients.std(0)
            else:
                std = u_train.new_zeros(0)
        reference = data["cmr_shape"] if data["cmr_shape"] is not None else data["truth_shape"]
        shown = figure(largest, std, reference, args.out / "shape_modes.png")
        figures["shape_modes"] = {
            "path": "shape_modes.png",
            "K": largest.num_modes,
            "modes_shown": shown,
            "coefficient_std": [round(float(s), 4) for s in std],
            "reference": "CMR SfM mean shape" if source == "cub" else "synthetic template",
        }

    metrics = {
        "data": source,
        "data_path": str(root / "cub") if source == "cub" else None,
        "quick": args.quick,
        "split": {
            "rule": "within each class, the images in image-id order alternate train, test",
            "images": len(keep),
            "train_images": int((~test).sum()),
            "test_images": int(test.sum()),
            "train_frames_with_flips": len(u_train),
            "validation_images": len(val_rows),
        },
        "protocol": {
            "queries": len(queries[0]),
            "test_images_evaluated": int(torch.unique(queries[0]).numel()),
            "validation_queries": len(val_queries[0]),
            "min_visible": MIN_VISIBLE,
            "thresholds": list(THRESHOLDS),
            "normalizer": "max(bbox width, bbox height)",
            "ridge_factors": list(RIDGE_FACTORS),
        },
        "fit": {"iterations": iterations, "gamma": args.gamma, "dtype": "float64"},
        "methods": methods,
        "figures": figures,
        "wall_seconds": time.perf_counter() - start,
        "threads": args.threads,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "commit": _commit(),
    }
    atomic_write_text(json.dumps(metrics, indent=2), args.out / "metrics.json")
    table = _table(metrics)
    protocol = metrics["protocol"]
    atomic_write_text(
        f"# CUB hide-one-keypoint PCK ({source}{', quick' if args.quick else ''})\n\n"
        f"{protocol['queries']} queries from {protocol['test_images_evaluated']} test images; "
        f"train {metrics['split']['train_images']} images (x2 with flips); "
        f"{iterations} cost evaluations per fit; {args.threads} threads; "
        f"wall time {metrics['wall_seconds']:.0f} s.\n\n{table}\n",
        args.out / "results.md",
    )
    print(table)
    print(f"wrote metrics.json, results.md and shape_modes.png to {args.out}")


if __name__ == "__main__":
    main()
