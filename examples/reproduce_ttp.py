"""Reproduce To The Point (Kokkinos & Kokkinos, NeurIPS 2021) on a category the project generates.

The main job of the README. It renders a synthetic deformable bird category (``ttp.data``,
ground-truth cameras, shapes and keypoints kept), trains TTP and the CMR-style baseline with and
without keypoint supervision, rigid and deformable (``ttp.models``), and evaluates them with the
field's protocols (``ttp.metrics``), in the layout of the paper's tables:

- Table 1: ``ttp_kp``, ``ttp_nokp``, ``ttp_rigid_kp``, ``ttp_rigid_nokp``, ``cmr_kp``, ``cmr_nokp``
  (kp: trained with keypoint supervision) on mask IoU, PCK at 0.1 and 0.15, and the ground-truth
  3D metrics the paper could not measure (rotation error, aligned vertex error);
- Table 2: ``ttp_kp`` evaluated with 1 to 4 rounds of the paper's alternating solve at test time;
- Table 3: ``ttp_kp`` trained with deformation bases of different sizes (K = 0 is the rigid one).

Usage::

    python examples/reproduce_ttp.py --quick --out results/ttp_quick     # <= 10 min, 2 cores
    python examples/reproduce_ttp.py --out results/ttp_full              # longer
    python examples/reproduce_ttp.py --template ../shared/data/templates/bird.obj \\
        --keypoints ../shared/data/templates/bird_keypoints.json --quick

Writes to ``--out``: ``metrics.json``, ``results.md``, ``qualitative.png``, ``training.png``,
``basis.png``, ``meshes/*.obj`` and each run's logs and checkpoints under ``runs/`` (a run that
finds its checkpoint resumes it, so an interrupted job continues where it stopped).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from tqdm.auto import tqdm

from ttp.data import SyntheticCategory, bird_template, load_template
from ttp.geometry import WeakPerspectiveCamera, so3_exp, vertex_normals
from ttp.models.cmr import CMRBaseline
from ttp.models.encoder import ResNet18Encoder
from ttp.models.evaluation import evaluate
from ttp.models.objective import LossWeights
from ttp.models.reconstruction import canonical_view
from ttp.models.trainer import TrainConfig, Trainer, seed_everything
from ttp.models.ttp_model import TTP
from ttp.render import interpolate, project_mesh, rasterize
from ttp.solvers import PoseDeformSolver

METHODS = ("ttp_kp", "ttp_nokp", "ttp_rigid_kp", "ttp_rigid_nokp", "cmr_kp", "cmr_nokp")
METRIC_NAMES = ("mask_iou", "pck_0.1", "pck_0.15", "rotation_error_deg", "vertex_error")

#: sizes of each mode; "tiny" is for the test suite (seconds, numbers meaningless)
PRESETS = {
    "tiny": dict(
        subdivisions=1,
        image_size=32,
        train_size=48,
        test_size=16,
        steps=4,
        rigid_steps=2,
        batch_size=8,
        width=4,
        num_basis=4,
        basis_sizes=(0, 2),
        render_size=16,
    ),
    "quick": dict(
        subdivisions=2,
        image_size=64,
        train_size=1024,
        test_size=200,
        steps=140,
        rigid_steps=40,
        batch_size=16,
        width=16,
        num_basis=8,
        basis_sizes=(0, 4, 8),
        render_size=32,
    ),
    "full": dict(
        subdivisions=3,
        image_size=64,
        train_size=5000,
        test_size=1000,
        steps=3000,
        rigid_steps=1000,
        batch_size=32,
        width=32,
        num_basis=16,
        basis_sizes=(0, 4, 8, 16),
        render_size=64,
    ),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="the <= 10 minute run")
    mode.add_argument("--tiny", action="store_true", help="a seconds-long smoke run")
    mode.add_argument("--full", action="store_true", help="the long run (the default)")
    parser.add_argument("--out", type=Path, default=None, help="output directory")
    parser.add_argument("--template", type=Path, default=None, help="a mesh instead of the bird")
    parser.add_argument("--keypoints", type=Path, default=None, help="its keypoint json")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--no-figures", action="store_true")
    for key, value in PRESETS["quick"].items():  # every preset size can be overridden
        nargs = "+" if isinstance(value, tuple) else None
        parser.add_argument(f"--{key.replace('_', '-')}", type=int, nargs=nargs, default=None)
    args = parser.parse_args(argv)
    args.mode = "tiny" if args.tiny else "quick" if args.quick else "full"
    for key, value in PRESETS[args.mode].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.basis_sizes = tuple(args.basis_sizes)
    if args.out is None:
        args.out = Path("results") / f"reproduce_ttp_{args.mode}"
    return args


def make_data(args: argparse.Namespace) -> tuple[object, SyntheticCategory, SyntheticCategory]:
    if args.template is not None:
        template = load_template(args.template, args.keypoints)
    else:
        template = bird_template(args.subdivisions)
    common = dict(
        image_size=args.image_size,
        template=template,
        seed=args.seed,
        cache_dir=args.out / "data",
        progress=True,
    )
    train = SyntheticCategory("train", size=args.train_size, **common)
    test = SyntheticCategory("test", size=args.test_size, **common)
    return train.template, train, test


def build_model(name: str, template, args: argparse.Namespace, num_basis: int | None = None):
    encoder = ResNet18Encoder(width=args.width)
    if name.startswith("cmr"):
        return CMRBaseline(template.verts, template.faces, encoder=encoder)
    rigid = "rigid" in name
    k = 0 if rigid else (args.num_basis if num_basis is None else num_basis)
    return TTP(template.verts, template.faces, num_basis=k, encoder=encoder)


def train_and_evaluate(run: str, method: str, template, train, test, args, num_basis=None):
    """Train one model (or resume it) and evaluate it; returns (model, metrics, seconds)."""
    seed_everything(args.seed)
    model = build_model(method, template, args, num_basis)
    keypoints = method.endswith("_kp")
    rigid = "rigid" in method or num_basis == 0
    sizes = dict(
        steps=args.steps,
        rigid_steps=args.steps if rigid else args.rigid_steps,
        batch_size=args.batch_size,
        render_size=args.render_size,
        seed=args.seed,
        checkpoint_every=max(args.steps // 4, 1),
    )
    if args.mode == "full":  # the original recipe's weights
        weights = LossWeights() if keypoints else LossWeights.without_keypoints()
        config = TrainConfig(weights=weights, **sizes)
    else:  # the weights measured for runs of a few hundred steps (see TrainConfig.quick)
        config = TrainConfig.quick(keypoints=keypoints, **sizes)
    trainer = Trainer(
        model,
        train,
        config,
        output_dir=args.out / "runs" / run,
        keypoint_matrix=template.keypoints,
        keypoint_flip=template.keypoint_flip,
    )
    start = time.perf_counter()
    trainer.fit()
    trainer.close()
    seconds = time.perf_counter() - start
    metrics = evaluate(model, test, keypoint_matrix=template.keypoints)
    return model, metrics, seconds


def shaded(verts: torch.Tensor, faces: torch.Tensor, camera: WeakPerspectiveCamera, size: int):
    """(B, H, W) grey Lambertian render and (B, H, W) mask, for the figures."""
    ndc = project_mesh(camera, verts)
    fragments = rasterize(ndc, faces, size)
    normals = vertex_normals(verts, faces) @ camera.rotation.transpose(1, 2)
    light = torch.tensor([0.3, -0.5, -0.8]) / math.sqrt(0.98)
    shade = (0.25 + 0.75 * (normals @ light).clamp(min=0))[..., None]  # light towards -z
    grey = interpolate(fragments, faces, shade)[..., 0, 0]
    return grey, fragments.foreground


def side_view(camera: WeakPerspectiveCamera, degrees: float = 90.0) -> WeakPerspectiveCamera:
    """The camera turned about the object's up axis (+z) by ``degrees``."""
    turn = so3_exp(torch.tensor([0.0, 0.0, math.radians(degrees)])).to(camera.rotation)
    return WeakPerspectiveCamera(camera.rotation @ turn, camera.translation, camera.scale)


@torch.no_grad()
def qualitative_figure(model, template, test, path: Path, count: int = 4) -> None:
    model.eval()
    batch = test.batch(list(range(count)))
    images = batch["image"]
    out = model(images)
    renders = model.render(out, images, silhouette=False, texture=True, mirrored=False)
    size = images.shape[-1]
    grey, mask = shaded(out.vertices, template.faces, out.camera, size)
    novel, novel_mask = shaded(out.vertices, template.faces, side_view(out.camera), size)
    columns = ["input", "regressed points", "mesh, solved camera", "textured", "new view"]
    fig, axes = plt.subplots(count, len(columns), figsize=(2.2 * len(columns), 2.2 * count))
    pix = (out.points2d + 1) * size / 2 - 0.5  # NDC to pixel coordinates for plotting
    for i in range(count):
        image = images[i].permute(1, 2, 0).numpy()
        panels = [
            image,
            image,
            torch.where(mask[i], grey[i], torch.ones_like(grey[i])).numpy(),
            renders.texture[i].permute(1, 2, 0).clamp(0, 1).numpy(),
            torch.where(novel_mask[i], novel[i], torch.ones_like(novel[i])).numpy(),
        ]
        for j, panel in enumerate(panels):
            ax = axes[i, j]
            ax.imshow(panel, cmap="gray", vmin=0, vmax=1)
            ax.set_axis_off()
            if i == 0:
                ax.set_title(columns[j], fontsize=8)
        visibility = out.visibility[i] if out.visibility is not None else torch.ones(pix.shape[1])
        axes[i, 1].scatter(pix[i, :, 0], pix[i, :, 1], s=2, c=visibility, cmap="viridis")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@torch.no_grad()
def basis_figure(model, template, path: Path, modes: int = 4, size: int = 96) -> None:
    basis = getattr(model, "basis", None)
    if basis is None or basis.shape[0] == 0:
        return
    verts = model.template
    modes = min(modes, basis.shape[0])
    # each mode drawn with an RMS vertex displacement of half the template's mean radius
    rms = basis[:modes].square().sum(-1).mean(-1).sqrt().clamp_min(1e-8)
    scale = 0.5 * verts.norm(dim=-1).mean() / rms
    rotation = canonical_view()[None]
    camera = WeakPerspectiveCamera(rotation, torch.zeros(1, 2), torch.full((1,), 0.45))
    fig, axes = plt.subplots(modes, 3, figsize=(6.6, 2.2 * modes), squeeze=False)
    for k in range(modes):
        for j, sign in enumerate((-1.0, 0.0, 1.0)):
            shape = verts + sign * scale[k] * basis[k]
            grey, mask = shaded(shape[None], template.faces, camera, size)
            axes[k, j].imshow(
                torch.where(mask[0], grey[0], torch.ones_like(grey[0])), cmap="gray", vmin=0, vmax=1
            )
            axes[k, j].set_axis_off()
            axes[k, j].set_title(f"mode {k}: {'-0+'[j]}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def training_figure(runs: Path, methods: list[str], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for method in methods:
        log = runs / method / "log.csv"
        if not log.is_file():
            continue
        rows = list(csv.DictReader(log.open()))
        ax.plot([int(r["step"]) for r in rows], [float(r["total"]) for r in rows], label=method)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_obj(path: Path, verts: torch.Tensor, faces: torch.Tensor) -> None:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    path.write_text("\n".join(lines) + "\n")


def _cell(metrics: dict, key: str) -> str:
    value = metrics.get(key)
    return "-" if value is None else f"{value:.3f}"


def metric_table(title: str, labels: list[str], rows: dict[str, dict]) -> list[str]:
    """A markdown table: one row per entry of ``rows``, the label columns then the metrics."""
    lines = [f"## {title}", "", "| " + " | ".join([*labels, *METRIC_NAMES]) + " |"]
    lines.append("|" + "---|" * (len(labels) + len(METRIC_NAMES)))
    for label, metrics in rows.items():
        cells = [label, *(_cell(metrics, k) for k in METRIC_NAMES)]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def results_markdown(report: dict) -> str:
    families = {"ttp": "TTP", "ttp_rigid": "TTP rigid", "cmr": "CMR"}
    table1 = {
        f"{families[name.rsplit('_', 1)[0]]} | {'yes' if name.endswith('_kp') else 'no'}": m
        for name, m in ((n, report["methods"].get(n)) for n in METHODS)
        if m is not None
    }
    lines = ["# TTP reproduction on the synthetic bird category", ""]
    lines += [f"Mode `{report['config']['mode']}`; {report['config']['summary']}.", ""]
    lines += metric_table("Table 1: TTP against the CMR baseline", ["method", "keypoints"], table1)
    lines += [
        "Mask IoU and PCK are the CUB/CMR protocols; rotation error (degrees) and vertex "
        "error (after similarity alignment, in units of the template's RMS radius) use "
        "the ground truth the paper could not measure. Higher is better for the first "
        "three, lower for the last two.",
        "",
    ]
    if report["iterations"]:
        title = "Table 2: solver iterations at test time (`ttp_kp`)"
        lines += metric_table(title, ["iterations"], report["iterations"])
    if report["basis"]:
        title = "Table 3: size of the deformation basis (keypoints on)"
        lines += metric_table(title, ["K"], report["basis"])
    lines += ["## Training time (seconds)", ""]
    lines += [f"- {name}: {seconds:.0f}" for name, seconds in report["seconds"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    template, train, test = make_data(args)
    report: dict = {"methods": {}, "iterations": {}, "basis": {}, "seconds": {}}
    models = {}
    runs = tqdm(args.methods, desc="methods", unit="run")
    for method in runs:
        runs.set_postfix_str(method)
        model, metrics, seconds = train_and_evaluate(method, method, template, train, test, args)
        report["methods"][method] = metrics
        report["seconds"][method] = seconds
        models[method] = model

    if "ttp_kp" in models:
        main_model = models["ttp_kp"]
        for n in tqdm(range(1, 5), desc="test-time iterations"):
            solver = PoseDeformSolver(
                n_iters=n, gamma=main_model.solver.gamma, method="alternate", check_values=False
            )
            report["iterations"][str(n)] = evaluate(
                main_model, test, keypoint_matrix=template.keypoints, solver=solver
            )
        for k in tqdm(args.basis_sizes, desc="basis sizes"):
            if k == 0 and "ttp_rigid_kp" in report["methods"]:
                report["basis"]["0"] = report["methods"]["ttp_rigid_kp"]
            elif k == args.num_basis:
                report["basis"][str(k)] = report["methods"]["ttp_kp"]
            else:
                _, metrics, seconds = train_and_evaluate(
                    f"ttp_kp_basis{k}", "ttp_kp", template, train, test, args, num_basis=k
                )
                report["basis"][str(k)] = metrics
                report["seconds"][f"ttp_kp_basis{k}"] = seconds

    summary = (
        f"{len(template.verts)}-vertex template, {args.image_size} px, {args.train_size} training "
        f"and {args.test_size} test images, {args.steps} steps ({args.rigid_steps} rigid) of "
        f"batch {args.batch_size}, encoder width {args.width}, K = {args.num_basis}"
    )
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    report["config"] = {**config, "summary": summary, "torch_threads": torch.get_num_threads()}
    report["seconds"]["total"] = time.perf_counter() - start
    (args.out / "metrics.json").write_text(json.dumps(report, indent=2, default=list) + "\n")
    (args.out / "results.md").write_text(results_markdown(report))

    meshes = args.out / "meshes"
    meshes.mkdir(exist_ok=True)
    if models:
        name = "ttp_kp" if "ttp_kp" in models else next(iter(models))
        with torch.no_grad():
            models[name].eval()
            out = models[name](test.batch(list(range(4)))["image"])
        for i in range(4):
            write_obj(meshes / f"{name}_test{i}.obj", out.vertices[i], template.faces)
        write_obj(meshes / "template.obj", template.verts, template.faces)
        if not args.no_figures:
            qualitative_figure(models[name], template, test, args.out / "qualitative.png")
            basis_figure(models[name], template, args.out / "basis.png")
            training_figure(args.out / "runs", list(models), args.out / "training.png")
    print(results_markdown(report))
    print(f"wrote {args.out} in {report['seconds']['total']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
