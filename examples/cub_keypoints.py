"""A category-level 3D keypoint model of CUB birds, learned from 2D keypoints only.

Learns a template and a K-mode deformation basis of the 15 CUB-200-2011 keypoints from the
2D annotations of a train split (:func:`ttp.nrsfm.fit_shape_model`: a rigid factorisation,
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

import numpy as np
import torch

from ttp.data import (
    cub_split,
    flip_keypoints,
    load_cub_keypoints,
    normalize_by_box,
    synthetic_cub_keypoints,
)
from ttp.metrics import (
    HideOneQueries,
    HideOneResult,
    hide_one_pck,
    hide_one_predictions,
    hide_one_queries,
    procrustes_mean_2d,
    similarity_align,
    similarity_align_2d,
)
from ttp.models import atomic_save_figure, atomic_write_text, check_writable_directory
from ttp.nrsfm import DeformableShapeModel, fit_shape_model
from ttp.solvers import PoseDeformSolver

ROOT = Path(__file__).resolve().parents[1]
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


def subset(count: int, limit: int | None) -> np.ndarray:
    """Indices of ``limit`` images spread evenly over the ``count`` (all if None)."""
    if limit is None or limit >= count:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, limit).round().astype(np.int64))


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


def with_ridge(model: DeformableShapeModel, ridge: float) -> DeformableShapeModel:
    """The same template and basis, solved with another ridge weight (absolute, the solver's
    ``gamma``)."""
    solver = PoseDeformSolver(gamma=ridge, max_iters=model.solver.options.max_iters,
                              check_values=False)  # fmt: skip
    return DeformableShapeModel(model.template, model.basis, solver, model.gauge_fix)


def solved_keypoints(model: DeformableShapeModel, converged: list[torch.Tensor]):
    """The hide-one predictor of a 3D model: its keypoints projected by the camera and shape
    solved on the visible ones (each call's ``converged`` appended to the list)."""

    def predict(points: torch.Tensor, visibility: torch.Tensor) -> torch.Tensor:
        out = model.solve(points, visibility)
        converged.append(out.converged)
        return out.projected

    return predict


def evaluate_3d(model: DeformableShapeModel, u: torch.Tensor, queries: HideOneQueries) -> dict:
    """Hide-one PCK of a 3D model, with the fraction of converged solves and the time."""
    t0 = time.perf_counter()
    converged: list[torch.Tensor] = []
    predicted = hide_one_predictions(solved_keypoints(model, converged), u, queries)
    result = hide_one_pck(predicted, u, queries, NORMALIZER, THRESHOLDS)
    return {
        "result": result,
        "converged": float(torch.cat(converged).double().mean()),
        "eval_seconds": time.perf_counter() - t0,
    }


def select_ridge(
    model: DeformableShapeModel, u: torch.Tensor, queries: HideOneQueries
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
        pck = evaluate_3d(with_ridge(model, ridge), u, queries)["result"].pck
        scores[ridge] = float(pck.mean())
        pck01[f"{ridge:.6g}"] = round(float(pck[0]), 4)
    return max(scores, key=scores.get), pck01


def evaluated(
    model: DeformableShapeModel, u: torch.Tensor, queries: HideOneQueries, names: tuple[str, ...]
) -> dict:
    """The metrics.json entry of a 3D model's hide-one evaluation."""
    found = evaluate_3d(model, u, queries)
    return {
        **report(found["result"], names),
        "converged": found["converged"],
        "eval_seconds": found["eval_seconds"],
    }


def report(result: HideOneResult, names: tuple[str, ...]) -> dict:
    """The metrics.json entry of a hide-one result: PCK per threshold and per part."""
    out = {f"pck@{t}": float(m) for t, m in zip(THRESHOLDS, result.pck, strict=True)}
    out["pck_per_part"] = {
        name: [round(float(x), 4) for x in result.per_keypoint[:, i]]
        for i, name in enumerate(names)
    }
    return out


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


def parse_args() -> argparse.Namespace:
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
    args.iterations = args.iterations or (QUICK_ITERATIONS if args.quick else FULL_ITERATIONS)
    args.max_images = args.max_images or (QUICK_IMAGES if args.quick else None)
    return args


def load_split(args: argparse.Namespace) -> dict:
    """The annotations, the split, the training instances with their flips, the queries."""
    root = data_root(args.data)
    has_cub = (root / "cub" / "part_locs.txt").is_file()
    if args.synthetic or not has_cub:
        if not args.synthetic:
            print(f"CUB annotations not found under {root / 'cub'}: using synthetic keypoints")
        data, source = synthetic_cub_keypoints(args.seed), "synthetic"
    else:
        data, source = load_cub_keypoints(root / "cub"), "cub"
    test_all = cub_split(data.classes)
    keep = subset(len(test_all), args.max_images)
    u = normalize_by_box(data.points[keep], data.visible[keep], data.box[keep])
    v = torch.as_tensor(data.visible[keep], dtype=torch.float64)
    test = torch.as_tensor(test_all[keep])
    mirrored = flip_keypoints(u[~test], v[~test], data.flip)  # the left/right flips
    validation_images = QUICK_VALIDATION_IMAGES if args.quick else VALIDATION_IMAGES
    val_rows = torch.as_tensor(subset(int((~test).sum()), validation_images))
    split = {
        "data": data,
        "source": source,
        "root": root,
        "images": len(keep),
        "u_train_unflipped": u[~test],
        "v_train_unflipped": v[~test],
        "u_train": torch.cat([u[~test], mirrored[0]]),
        "v_train": torch.cat([v[~test], mirrored[1]]),
        "u_test": u[test],
        "queries": hide_one_queries(v[test], MIN_VISIBLE),
        "u_val": u[~test][val_rows],
        "val_queries": hide_one_queries(v[~test][val_rows], MIN_VISIBLE),
    }
    print(
        f"{source}: {len(keep)} images, train {int((~test).sum())} (x2 with flips), "
        f"test {int(test.sum())}, {len(split['queries'].image)} hidden-part queries",
        flush=True,
    )
    return split


def layout_baseline(split: dict) -> dict:
    """The mean 2D layout of the train images, aligned to the remaining keypoints."""
    t0 = time.perf_counter()
    layout = procrustes_mean_2d(split["u_train_unflipped"], split["v_train_unflipped"])
    fit_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()

    def aligned_layout(points: torch.Tensor, visibility: torch.Tensor) -> torch.Tensor:
        source = layout.expand(len(points), -1, -1)
        return similarity_align_2d(source, points, visibility, allow_mirror=True).apply(source)

    u, queries = split["u_test"], split["queries"]
    predicted = hide_one_predictions(aligned_layout, u, queries)
    return {
        "K": None,
        **report(hide_one_pck(predicted, u, queries, NORMALIZER, THRESHOLDS), split["data"].names),
        "fit_seconds": fit_seconds,
        "eval_seconds": time.perf_counter() - t0,
    }


def sfm_baseline(split: dict) -> dict:
    """CMR's SfM mean shape as a fixed rigid model."""
    shape = torch.as_tensor(split["data"].sfm_shape, dtype=torch.float64)
    cmr = DeformableShapeModel(shape, solver=PoseDeformSolver(check_values=False))
    result = {"K": 0, **evaluated(cmr, split["u_test"], split["queries"], split["data"].names)}
    result["fit_seconds"] = 0.0
    pck = f"PCK@0.1 {result['pck@0.1']:.4f}, PCK@0.15 {result['pck@0.15']:.4f}"
    print(f"CMR SfM mean shape: {pck} (test {result['eval_seconds']:.0f} s)", flush=True)
    return result


def fit_and_evaluate(
    k: int, split: dict, args: argparse.Namespace, generator: torch.Generator
) -> tuple[DeformableShapeModel, dict]:
    """Fit the K-mode model, choose its test-time ridge on the validation queries, evaluate."""
    names = split["data"].names
    t0 = time.perf_counter()
    model, history = fit_shape_model(
        split["u_train"], split["v_train"], num_modes=k, iterations=args.iterations,
        gamma=args.gamma, generator=generator,
    )  # fmt: skip
    fit_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    ridge, validation = select_ridge(model, split["u_val"], split["val_queries"])
    select_seconds = time.perf_counter() - t0
    result = evaluated(with_ridge(model, ridge), split["u_test"], split["queries"], names)
    if ridge != history.gamma:
        as_fit = evaluated(model, split["u_test"], split["queries"], names)
        result["eval_seconds"] += as_fit["eval_seconds"]
    else:
        as_fit = result
    entry = {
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
        "fit_loss_rigid_init": history.rigid_loss,
        "fit_loss_first": history.loss[0],
        "fit_loss_final": history.loss[-1],
    }
    name = "rigid (K = 0)" if k == 0 else f"K = {k}"
    print(
        f"{name}: PCK@0.1 {result['pck@0.1']:.4f}, PCK@0.15 {result['pck@0.15']:.4f} "
        f"(fit {fit_seconds:.0f} s, ridge selection {select_seconds:.0f} s, "
        f"test {result['eval_seconds']:.0f} s)",
        flush=True,
    )
    return model, entry


def modes_figure(model: DeformableShapeModel, split: dict, path: Path) -> dict:
    """The figure of the largest model's template and main modes, and its metrics entry."""
    data, u_train, v_train = split["data"], split["u_train"], split["v_train"]
    with torch.no_grad():
        rows = torch.as_tensor(subset(len(u_train), 2000))
        if model.num_modes:
            std = model.solve(u_train[rows], v_train[rows]).coefficients.std(0)
        else:
            std = u_train.new_zeros(0)
    reference = data.sfm_shape if data.sfm_shape is not None else data.true_shape
    shown = figure(model, std, reference, path)
    return {
        "path": path.name,
        "K": model.num_modes,
        "modes_shown": shown,
        "coefficient_std": [round(float(s), 4) for s in std],
        "reference": "CMR SfM mean shape" if split["source"] == "cub" else "synthetic template",
    }


def write_report(metrics: dict, out: Path) -> str:
    """metrics.json and results.md; returns the table."""
    atomic_write_text(json.dumps(metrics, indent=2), out / "metrics.json")
    table = _table(metrics)
    protocol, source = metrics["protocol"], metrics["data"]
    atomic_write_text(
        f"# CUB hide-one-keypoint PCK ({source}{', quick' if metrics['quick'] else ''})\n\n"
        f"{protocol['queries']} queries from {protocol['test_images_evaluated']} test images; "
        f"train {metrics['split']['train_images']} images (x2 with flips); "
        f"{metrics['fit']['iterations']} cost evaluations per fit; {metrics['threads']} "
        f"threads; wall time {metrics['wall_seconds']:.0f} s.\n\n{table}\n",
        out / "results.md",
    )
    return table


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    split = load_split(args)
    methods = {"mean 2D layout": layout_baseline(split)}
    if split["data"].sfm_shape is not None:
        methods["CMR SfM mean shape (rigid)"] = sfm_baseline(split)
    largest = None
    generator = torch.Generator().manual_seed(args.seed)
    for k in sorted(set(args.modes)):
        largest, entry = fit_and_evaluate(k, split, args, generator)
        methods["rigid (K = 0)" if k == 0 else f"K = {k}"] = entry
    figures = {}
    if largest is not None:
        figures["shape_modes"] = modes_figure(largest, split, args.out / "shape_modes.png")
    queries, val_queries = split["queries"], split["val_queries"]
    train_images = len(split["u_train_unflipped"])
    metrics = {
        "data": split["source"],
        "data_path": str(split["root"] / "cub") if split["source"] == "cub" else None,
        "quick": args.quick,
        "split": {
            "rule": "within each class, the images in image-id order alternate train, test",
            "images": split["images"],
            "train_images": train_images,
            "test_images": len(split["u_test"]),
            "train_frames_with_flips": len(split["u_train"]),
            "validation_images": len(split["u_val"]),
        },
        "protocol": {
            "queries": len(queries.image),
            "test_images_evaluated": int(torch.unique(queries.image).numel()),
            "validation_queries": len(val_queries.image),
            "min_visible": MIN_VISIBLE,
            "thresholds": list(THRESHOLDS),
            "normalizer": "max(bbox width, bbox height)",
            "ridge_factors": list(RIDGE_FACTORS),
        },
        "fit": {"iterations": args.iterations, "gamma": args.gamma, "dtype": "float64"},
        "methods": methods,
        "figures": figures,
        "wall_seconds": time.perf_counter() - start,
        "threads": args.threads,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "commit": _commit(),
    }
    print(write_report(metrics, args.out))
    print(f"wrote metrics.json, results.md and shape_modes.png to {args.out}")


if __name__ == "__main__":
    main()
