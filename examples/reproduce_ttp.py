"""Reproduce To The Point (Kokkinos & Kokkinos, NeurIPS 2021) on a category the project generates.

The main job of the README. It renders a synthetic deformable bird category (``ttp.data``,
ground-truth cameras, shapes and keypoints kept), trains TTP and the CMR-style baseline with and
without keypoint supervision, rigid and deformable (``ttp.models``), and evaluates them with the
field's protocols (``ttp.metrics``), in the layout of the paper's tables:

- Table 1: ``ttp_kp``, ``ttp_nokp``, ``ttp_rigid_kp``, ``ttp_rigid_nokp``, ``cmr_kp``, ``cmr_nokp``
  (kp: trained with keypoint supervision) on mask IoU, PCK at 0.1 and 0.15, and the ground-truth
  3D metrics the paper could not measure (rotation error, mean and median, aligned vertex
  error); and two diagnostic rows: ``oracle_camera`` (the CMR model with the same encoder
  trained with the ground-truth camera as well: what the budget can learn of the viewpoint)
  and ``ttp_joint_kp`` (TTP trained with the library's joint solver instead of the paper's
  alternation);
- Table 2: ``ttp_kp`` evaluated with 1 to 4 rounds of the paper's alternating solve at test
  time, and with the joint solver (no new training);
- Table 3: ``ttp_kp`` trained with deformation bases of different sizes (K = 0 is
  ``ttp_rigid_kp`` and K = ``--num-basis`` is ``ttp_kp``: only other sizes train anew).

The keypoint-free rows (``*_nokp``) see masks only. By default they train with a camera
multiplex (UCMR's answer to learning viewpoint without keypoints; ``ttp.models.CameraMultiplex``):
each training mask is matched by the template's silhouette over a grid of the pose prior's
rotations, and the template's keypoints projected by the best camera supervise the model as
annotated keypoints would; ``--no-multiplex`` trains them on the silhouette terms alone.

Usage::

    python examples/reproduce_ttp.py --out results/ttp_quick            # quick: <= 10 min, 2 cores
    python examples/reproduce_ttp.py --medium --out results/ttp_medium  # sized for an hour
    python examples/reproduce_ttp.py --full --out results/ttp_full      # hours
    python examples/reproduce_ttp.py --template MESH.obj --keypoints KEYPOINTS.json

The trainings run ``--jobs`` at a time in worker processes (default: two on a machine with two
or more cores, one torch thread each: a training step of these small models does not get
faster with a second thread, two trainings side by side take the time of one).

Writes to ``--out``: ``metrics.json``, ``results.md``, ``qualitative.png``, ``training.png``,
``basis.png``, ``rotation_errors.png``, ``meshes/*.obj`` and each run's logs, checkpoint,
final model and test metrics (``metrics.json``, written as the run ends) under ``runs/`` (a
run that finds its checkpoint resumes it, so an interrupted job continues where it stopped;
checkpoints come every 100 steps at most, minutes of the full mode). Every file is written
atomically.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import platform
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from tqdm.auto import tqdm

from ttp.data import Relabelled, SyntheticCategory, bird_template, load_template
from ttp.geometry import WeakPerspectiveCamera, save_mesh, so3_exp
from ttp.metrics import rotation_error
from ttp.models import (
    METRICS,
    TTP,
    CameraMultiplex,
    CMRBaseline,
    LossWeights,
    ResNet18Encoder,
    TrainConfig,
    Trainer,
    atomic_save,
    atomic_save_figure,
    atomic_write_text,
    canonical_view,
    check_writable_directory,
    multiplex_keypoints,
    per_image_metrics,
    seed_everything,
    shape_error_sources,
    summarize,
)
from ttp.render import render_shaded
from ttp.solvers import PoseDeformSolver

METHODS = ("ttp_kp", "ttp_nokp", "ttp_rigid_kp", "ttp_rigid_nokp", "cmr_kp", "cmr_nokp")
DIAGNOSTICS = ("oracle_camera", "ttp_joint_kp")
MODES = ("tiny", "quick", "medium", "full")
#: TTP's head in each mode: the paper's linear layer learns the viewpoint too slowly for the
#: minutes of the quick and medium modes (docs/reproduce_ttp.rst has both)
HEADS = {"tiny": "linear", "quick": "soft_argmax", "medium": "soft_argmax", "full": "linear"}

#: sizes of each mode; "tiny" is for the test suite (seconds, numbers meaningless)
PRESETS = {
    "tiny": dict(
        subdivisions=1,
        image_size=32,
        train_size=48,
        test_size=16,
        steps=4,
        rigid_steps=2,
        diagnostic_steps=2,
        batch_size=8,
        width=4,
        num_basis=4,
        basis_sizes=(0, 2, 4),
        render_size=16,
        train_rounds=1,
    ),
    "quick": dict(
        subdivisions=2,
        image_size=64,
        train_size=4096,
        test_size=200,
        steps=1300,
        rigid_steps=430,
        diagnostic_steps=400,
        batch_size=16,
        width=16,
        num_basis=8,
        basis_sizes=(0, 8),
        render_size=64,
        train_rounds=1,
    ),
    "medium": dict(
        subdivisions=2,
        image_size=64,
        train_size=16384,
        test_size=500,
        steps=4000,
        rigid_steps=1000,
        diagnostic_steps=2000,
        batch_size=16,
        width=16,
        num_basis=8,
        basis_sizes=(0, 4, 8),
        render_size=64,
        train_rounds=1,
    ),
    "full": dict(
        subdivisions=3,
        image_size=64,
        train_size=5000,
        test_size=1000,
        steps=3000,
        rigid_steps=1000,
        diagnostic_steps=3000,
        batch_size=32,
        width=32,
        num_basis=16,
        basis_sizes=(0, 4, 8, 16),
        render_size=64,
        train_rounds=4,
    ),
}


@dataclasses.dataclass(frozen=True)
class Run:
    """One training: its name (its folder under ``runs/``), method, basis size and steps."""

    name: str
    method: str
    num_basis: int
    steps: int


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="the <= 10 minute run (default)")
    mode.add_argument("--tiny", action="store_true", help="a seconds-long smoke run")
    mode.add_argument("--medium", action="store_true", help="a run sized for an hour")
    mode.add_argument("--full", action="store_true", help="the long run (hours on a CPU)")
    parser.add_argument("--out", type=Path, default=None, help="output directory")
    parser.add_argument("--template", type=Path, default=None, help="a mesh instead of the bird")
    parser.add_argument("--keypoints", type=Path, default=None, help="its keypoint json")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=None, help="trainings at once")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per training")
    parser.add_argument(
        "--head",
        choices=("linear", "soft_argmax"),
        default=None,
        help="TTP's head: the paper's linear layer or a spatial soft-argmax (mode default)",
    )
    parser.add_argument("--methods", nargs="+", choices=METHODS + DIAGNOSTICS, default=None)
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument(
        "--no-multiplex",
        dest="multiplex",
        action="store_false",
        help="train the keypoint-free rows on the silhouette terms alone (no camera multiplex)",
    )
    for key, value in PRESETS["quick"].items():  # every preset size can be overridden
        nargs = "+" if isinstance(value, tuple) else None
        parser.add_argument(f"--{key.replace('_', '-')}", type=int, nargs=nargs, default=None)
    args = parser.parse_args(argv)
    args.mode = next((m for m in MODES if getattr(args, m)), "quick")
    for key, value in PRESETS[args.mode].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.basis_sizes = tuple(args.basis_sizes)
    if args.methods is None:
        args.methods = list(METHODS + DIAGNOSTICS)
    if args.head is None:
        args.head = HEADS[args.mode]
    if args.jobs is None:
        args.jobs = 2 if (os.cpu_count() or 1) >= 2 else 1
    if args.jobs < 1:
        parser.error(f"--jobs: expected a positive int, got {args.jobs}")
    if args.threads is None:
        args.threads = 1 if args.jobs > 1 else torch.get_num_threads()
    if args.out is None:
        args.out = Path("results") / f"reproduce_ttp_{args.mode}"
    _check_writable(parser, args.out)
    return args


def _check_writable(parser: argparse.ArgumentParser, out: Path) -> None:
    """Fail before any work when ``--out`` cannot be created or written."""
    try:
        check_writable_directory(out)
    except OSError as error:
        parser.error(f"--out: {error}")


def make_data(args: argparse.Namespace, *, progress: bool = False):
    """(template, train split, test split), cached under ``--out/data``."""
    if args.template is not None:
        template = load_template(args.template, args.keypoints)
    else:
        template = bird_template(args.subdivisions)
    common = dict(
        image_size=args.image_size,
        template=template,
        seed=args.seed,
        cache_dir=args.out / "data",
        progress=progress,
        num_workers=args.jobs if progress else 0,
    )
    train = SyntheticCategory("train", size=args.train_size, **common)
    test = SyntheticCategory("test", size=args.test_size, **common)
    return train.template, train, test


def plan_runs(args: argparse.Namespace) -> list[Run]:
    """The trainings the chosen methods need, the longest first (for the worker pool)."""
    runs = []
    for method in args.methods:
        steps = args.diagnostic_steps if method in DIAGNOSTICS else args.steps
        k = 0 if "rigid" in method or method.startswith(("cmr", "oracle")) else args.num_basis
        runs.append(Run(method, method, k, steps))
    if "ttp_kp" in args.methods:
        shared = {0: "ttp_rigid_kp", args.num_basis: "ttp_kp"}
        for k in args.basis_sizes:
            if shared.get(k) not in args.methods:
                runs.append(Run(f"ttp_kp_basis{k}", "ttp_kp", k, args.steps))
    cost = {"cmr": 0.5, "oracle": 0.5}  # a CMR step costs about half a TTP step
    return sorted(runs, key=lambda r: -r.steps * cost.get(r.method.split("_")[0], 1.0))


def build_model(run: Run, template, args: argparse.Namespace):
    encoder = ResNet18Encoder(width=args.width)
    if run.method.startswith(("cmr", "oracle")):
        return CMRBaseline(template.verts, template.faces, encoder=encoder)
    solver = None  # the paper's alternation, TTP's default (four rounds)
    training_solver = None
    if run.method == "ttp_joint_kp":
        solver = PoseDeformSolver(gamma=1e-2, method="joint", check_values=False)
    elif args.train_rounds != 4:  # trained with fewer rounds, evaluated with four
        training_solver = PoseDeformSolver(
            n_iters=args.train_rounds, gamma=1e-2, method="alternate", check_values=False
        )
    return TTP(
        template.verts,
        template.faces,
        num_basis=run.num_basis,
        encoder=encoder,
        solver=solver,
        training_solver=training_solver,
        head=args.head,
    )


def uses_multiplex(run: Run, args: argparse.Namespace) -> bool:
    """Whether a run trains on the multiplex's keypoints (the keypoint-free rows, by default)."""
    return args.multiplex and run.method.endswith("_nokp")


def multiplex_labels(train, template, args: argparse.Namespace) -> dict[str, torch.Tensor]:
    """The camera multiplex's keypoints for the training split (computed once, cached under
    ``--out``), and how far its cameras are from the truth (a diagnostic, not used)."""
    step, size = 10.0, 32  # the grid's spacing (degrees) and the matching frame (pixels)
    # named after the split's cache file (its digest of every setting, the pose prior's
    # included) and the multiplex's own settings (the twin rule: from above)
    name = f"multiplex-{train.cache_path.stem}-grid{step:g}-size{size}-above.pt"
    path = args.out / "data" / name
    if path.is_file():
        return torch.load(path, weights_only=True)
    verts = template.verts.to(torch.float32)
    multiplex = CameraMultiplex(verts, template.faces, train.pose.grid(step), size=size)
    keypoints, visibility, errors, twins = [], [], [], []
    for start in range(0, len(train), 512):
        batch = train.batch(list(range(start, min(start + 512, len(train)))))
        fit = multiplex(batch["mask"].to(torch.float32))
        kp, vis = multiplex_keypoints(
            fit, verts, template.faces, template.keypoints.to(verts), args.image_size
        )
        keypoints.append(kp), visibility.append(vis), twins.append(fit.twin)
        errors.append(rotation_error(fit.camera.rotation, batch["rotation"].to(verts)))
    labels = {
        "keypoints": torch.cat(keypoints),
        "keypoint_visibility": torch.cat(visibility),
        "rotation_error_deg": torch.cat(errors),
        "twin": torch.cat(twins),
    }
    atomic_save(labels, path)
    return labels


def train_config(run: Run, args: argparse.Namespace) -> TrainConfig:
    keypoints = run.method.endswith("_kp") or run.method == "oracle_camera"
    keypoints = keypoints or uses_multiplex(run, args)  # the multiplex's keypoints
    rigid = run.num_basis == 0 and not run.method.startswith(("cmr", "oracle"))
    rigid_steps = round(run.steps * args.rigid_steps / args.steps)
    sizes = dict(
        steps=run.steps,
        rigid_steps=run.steps if rigid else min(rigid_steps, run.steps),
        batch_size=args.batch_size,
        render_size=args.render_size,
        seed=args.seed,
        checkpoint_every=min(max(run.steps // 4, 1), 100),  # a stop loses <= 100 steps
        progress=False,
    )
    if args.mode == "full":  # the original recipe's weights
        weights = LossWeights() if keypoints else LossWeights.without_keypoints()
        config = TrainConfig(weights=weights, **sizes)
    else:  # the recipe measured for CPU runs of minutes (see TrainConfig.quick)
        config = TrainConfig.quick(keypoints=keypoints, **sizes)
    if run.method == "oracle_camera":
        config = config.replace(weights=dataclasses.replace(config.weights, camera=1.0))
    return config


#: the arguments that change what a run trains, besides its method, basis size and steps
TRAINING_ARGS = (
    "mode", "seed", "template", "keypoints", "subdivisions", "image_size", "train_size",
    "rigid_steps", "batch_size", "width", "render_size",
)  # fmt: skip


def run_settings(run: Run, args: argparse.Namespace) -> dict[str, object]:
    """What a run's folder was trained with (``runs/NAME/settings.json``)."""
    settings = {k: getattr(args, k) for k in TRAINING_ARGS}
    settings.update(method=run.method, num_basis=run.num_basis, steps=run.steps)
    if run.method.startswith("ttp"):
        settings.update(head=args.head, train_rounds=args.train_rounds)
    settings["multiplex"] = uses_multiplex(run, args)
    return json.loads(json.dumps(settings, default=str))


def claim_run_folders(runs: list[Run], args: argparse.Namespace) -> None:
    """Record each run's settings in its folder, or refuse (before any work) to resume a
    folder trained with other ones: its checkpoint would silently continue another run."""
    for run in runs:
        folder = args.out / "runs" / run.name
        path = folder / "settings.json"
        settings = run_settings(run, args)
        if path.is_file():
            stored = json.loads(path.read_text())
            changed = sorted(
                k for k in stored.keys() | settings.keys() if stored.get(k) != settings.get(k)
            )
            if changed:
                diff = ", ".join(f"{k} {stored.get(k)!r} -> {settings.get(k)!r}" for k in changed)
                raise SystemExit(
                    f"--out: {folder} was trained with other settings ({diff}); use another "
                    "--out, or delete that folder to train it anew"
                )
        else:
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(json.dumps(settings, indent=2) + "\n", path)


def train_run(run: Run, args: argparse.Namespace) -> dict[str, object]:
    """Train one run (or resume it), save its model, evaluate it: the job of a worker."""
    torch.set_num_threads(args.threads)
    template, train, test = make_data(args)
    if uses_multiplex(run, args):
        labels = multiplex_labels(train, template, args)
        fields = {k: labels[k] for k in ("keypoints", "keypoint_visibility")}
        train = Relabelled(train, fields)
    seed_everything(args.seed)
    model = build_model(run, template, args)
    folder = args.out / "runs" / run.name
    trainer = Trainer(
        model,
        train,
        train_config(run, args),
        output_dir=folder,
        keypoint_matrix=template.keypoints,
        keypoint_flip=template.keypoint_flip,
    )
    start = time.perf_counter()
    trainer.fit()
    trainer.close()
    seconds = time.perf_counter() - start
    atomic_save(model.state_dict(), folder / "model.pt")
    values = per_image_metrics(model, test, keypoint_matrix=template.keypoints)
    # the run's own row at once: a long job's finished runs are readable before its tables
    atomic_write_text(json.dumps(summarize(values), indent=2) + "\n", folder / "metrics.json")
    return {"run": run, "values": values, "seconds": seconds}


def load_model(run: Run, template, args: argparse.Namespace):
    model = build_model(run, template, args)
    state = torch.load(args.out / "runs" / run.name / "model.pt", weights_only=True)
    model.load_state_dict(state)
    return model.eval()


def _exit_with_parent(parent: int) -> None:
    """A worker's initializer: end the worker when the main process is gone (killed with
    SIGKILL or SIGTERM it cannot stop its pool; the workers would train on, orphaned)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def run_all(runs: list[Run], args: argparse.Namespace) -> list[dict[str, object]]:
    """Every run, ``args.jobs`` at a time (in this process when one)."""
    bar = tqdm(total=len(runs), desc="trainings", unit="run")
    results = []
    with bar:
        if args.jobs == 1:
            for run in runs:
                bar.set_postfix_str(run.name)
                results.append(train_run(run, args))
                bar.update(1)
            return results
        pool = ProcessPoolExecutor(
            args.jobs,
            mp_context=get_context("spawn"),
            initializer=_exit_with_parent,
            initargs=(os.getpid(),),
        )
        with pool:
            futures = [pool.submit(train_run, run, args) for run in runs]
            for future in as_completed(futures):
                results.append(future.result())
                bar.set_postfix_str(f"{results[-1]['run'].name} done")
                bar.update(1)
    order = {run.name: i for i, run in enumerate(runs)}
    return sorted(results, key=lambda r: order[r["run"].name])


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
    grey, mask = render_shaded(out.vertices, template.faces, out.camera, size)
    novel, novel_mask = render_shaded(out.vertices, template.faces, side_view(out.camera), size)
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
    save_figure(fig, path)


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
            grey, mask = render_shaded(shape[None], template.faces, camera, size)
            axes[k, j].imshow(
                torch.where(mask[0], grey[0], torch.ones_like(grey[0])), cmap="gray", vmin=0, vmax=1
            )
            axes[k, j].set_axis_off()
            axes[k, j].set_title(f"mode {k}: {'-0+'[j]}", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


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
    save_figure(fig, path)


def save_figure(fig, path: Path) -> None:
    """Write the figure atomically (never a half-written PNG) and close it."""
    try:
        atomic_save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def rotation_figure(errors: dict[str, torch.Tensor], path: Path) -> None:
    """One histogram of the test rotation errors per method."""
    columns = 4
    rows = math.ceil(len(errors) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(2.6 * columns, 2.0 * rows), squeeze=False)
    bins = torch.linspace(0, 180, 19).tolist()
    for ax, (name, values) in zip(axes.flat, errors.items(), strict=False):
        ax.hist(values.tolist(), bins=bins, color="tab:blue")
        ax.set_title(f"{name}: median {float(values.median()):.0f} deg", fontsize=8)
        ax.set_xticks([0, 45, 90, 135, 180])
        ax.tick_params(labelsize=7)
    for ax in axes.flat[len(errors) :]:
        ax.set_axis_off()
    fig.supxlabel("test rotation error (degrees)", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def _cell(metrics: dict, key: str) -> str:
    value = metrics.get(key)
    return "-" if value is None else f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"


def metric_table(title: str, labels: list[str], rows: dict[str, dict]) -> list[str]:
    """A markdown table: one row per entry of ``rows``, the label columns then the metrics."""
    names = [n.replace("rotation_error", "rot").replace("_deg", "") for n in METRICS]
    lines = [f"## {title}", "", "| " + " | ".join([*labels, *names]) + " |"]
    lines.append("|" + "---|" * (len(labels) + len(METRICS)))
    for label, metrics in rows.items():
        cells = [label, *(_cell(metrics, k) for k in METRICS)]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def results_markdown(report: dict) -> str:
    families = {"ttp": "TTP", "ttp_rigid": "TTP rigid", "cmr": "CMR"}
    table1 = {
        f"{families[name.rsplit('_', 1)[0]]} | {'yes' if name.endswith('_kp') else 'no'}": m
        for name, m in ((n, report["methods"].get(n)) for n in METHODS)
        if m is not None
    }
    labels = {"oracle_camera": "oracle camera | yes", "ttp_joint_kp": "TTP, joint solver | yes"}
    table1.update({labels[n]: report["methods"][n] for n in DIAGNOSTICS if n in report["methods"]})
    config = report["config"]
    lines = ["# TTP reproduction on the synthetic bird category", ""]
    lines += [f"Mode `{config['mode']}`, seed {config['seed']}; {config['summary']}.", ""]
    lines += metric_table("Table 1: TTP against the CMR baseline", ["method", "keypoints"], table1)
    lines += [
        "Mask IoU and PCK are the CUB/CMR protocols (the silhouette at TTP's evaluation "
        "sharpness, sigma 1e-4 in squared NDC units); rotation error (degrees, mean and "
        "median) and vertex error (after similarity alignment, in units of the template's "
        "RMS radius) use the ground truth the paper could not measure. Higher is better for "
        "the first three, lower for the last three. The last two rows are diagnostics, "
        f"trained for {config['diagnostic_steps']} steps.",
        "",
    ]
    if report.get("multiplex"):
        m = report["multiplex"]
        lines += [
            "The keypoint-free rows see masks only: they trained on the keypoints of a camera "
            "multiplex (the template matched to each training mask over a grid of the pose "
            "prior's rotations), whose cameras are off the truth by a median of "
            f"{m['rotation_error_median_deg']:.1f} degrees (mean {m['rotation_error_deg']:.1f}) "
            "on the training images.",
            "",
        ]
    if report["iterations"]:
        title = "Table 2: the solve at test time (`ttp_kp`; rounds of the alternation, joint)"
        lines += metric_table(title, ["solver"], report["iterations"])
    if report["basis"]:
        title = "Table 3: size of the deformation basis (keypoints on)"
        lines += metric_table(title, ["K"], report["basis"])
    if report.get("shape"):
        lines += ["## Table 4: where the shape error comes from (`ttp_kp`)", ""]
        lines += ["| solve | vertex error |", "|---|---|"]
        lines += [f"| {k} | {v['vertex_error']:.4f} |" for k, v in report["shape"].items()]
        lines += [
            "",
            "The model's solver with its learned basis or the generator's true bend modes, on "
            "its regressed points or on the exact projections of the true shapes (visible "
            "vertices): a basis that cannot express the bends shows in the fourth row, points "
            "too inaccurate to carry them in the fifth.",
            "",
        ]
    lines += ["## Training time (seconds)", ""]
    lines += [f"- {name}: {seconds:.0f}" for name, seconds in report["seconds"].items()]
    return "\n".join(lines) + "\n"


def cpu_name() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux), else the machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def solver_table(model, test, template) -> dict[str, dict]:
    """Table 2: the trained ``ttp_kp`` with 1 to 4 rounds of the alternation, and joint."""
    rows = {}
    gamma = model.solver.gamma
    solvers = {
        f"alternate, {n} round{'s' if n > 1 else ''}": PoseDeformSolver(
            n_iters=n, gamma=gamma, method="alternate", check_values=False
        )
        for n in range(1, 5)
    }
    solvers["joint"] = PoseDeformSolver(gamma=gamma, method="joint", check_values=False)
    for label, solver in tqdm(solvers.items(), desc="test-time solves"):
        values = per_image_metrics(model, test, keypoint_matrix=template.keypoints, solver=solver)
        rows[label] = summarize(values)
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(max(args.threads * args.jobs, 1))
    runs = plan_runs(args)
    claim_run_folders(runs, args)  # before any work
    template, train, test = make_data(args, progress=True)  # renders the caches once, in parallel
    multiplex = None
    if any(uses_multiplex(run, args) for run in runs):  # once, before the workers need it
        labels = multiplex_labels(train, template, args)
        errors = labels["rotation_error_deg"]
        multiplex = {
            "rotation_error_deg": float(errors.mean()),
            "rotation_error_median_deg": float(errors.median()),
            "twin_fraction": float(labels["twin"].float().mean()),
        }
    results = run_all(runs, args)

    report: dict = {"methods": {}, "iterations": {}, "basis": {}, "shape": {}, "seconds": {}}
    by_name = {r["run"].name: r for r in results}
    for result in results:
        run = result["run"]
        report["seconds"][run.name] = result["seconds"]
        if run.name == run.method:
            report["methods"][run.name] = summarize(result["values"])
    if "ttp_kp" in by_name:
        shared = {0: "ttp_rigid_kp", args.num_basis: "ttp_kp"}
        for k in args.basis_sizes:
            name = shared.get(k) if shared.get(k) in by_name else f"ttp_kp_basis{k}"
            report["basis"][str(k)] = summarize(by_name[name]["values"])
        main_model = load_model(by_name["ttp_kp"]["run"], template, args)
        report["iterations"] = solver_table(main_model, test, template)
        if main_model.num_basis:
            values = shape_error_sources(main_model, test, template.modes, template.verts)
            report["shape"] = {k: {"vertex_error": v} for k, v in values.items()}

    summary = (
        f"{len(template.verts)}-vertex template, {args.image_size} px, {args.train_size} training "
        f"and {args.test_size} test images, {args.steps} steps ({args.rigid_steps} rigid) of "
        f"batch {args.batch_size}, encoder width {args.width}, TTP head {args.head}, "
        f"K = {args.num_basis}, TTP trained with {args.train_rounds} round"
        f"{'s' if args.train_rounds > 1 else ''} of the alternation (evaluated with 4)"
    )
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    report["config"] = {**config, "summary": summary}
    report["mode"] = args.mode
    report["multiplex"] = multiplex
    report["seed"] = args.seed
    report["machine"] = {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "jobs": args.jobs,
        "threads_per_job": args.threads,
        "torch": torch.__version__,
    }
    meshes = args.out / "meshes"
    meshes.mkdir(exist_ok=True)
    if results:
        name = "ttp_kp" if "ttp_kp" in by_name else results[0]["run"].name
        model = load_model(by_name[name]["run"], template, args)
        with torch.no_grad():
            out = model(test.batch(list(range(4)))["image"])
        for i in range(4):
            save_mesh(meshes / f"{name}_test{i}.obj", out.vertices[i], template.faces)
        save_mesh(meshes / "template.obj", template.verts, template.faces)
        if not args.no_figures:
            qualitative_figure(model, template, test, args.out / "qualitative.png")
            basis_figure(model, template, args.out / "basis.png")
            names = [r["run"].name for r in results]
            training_figure(args.out / "runs", names, args.out / "training.png")
            errors = {
                n: report_values["rotation_error_deg"]
                for n, report_values in ((n, by_name[n]["values"]) for n in names)
                if "rotation_error_deg" in report_values
            }
            rotation_figure(errors, args.out / "rotation_errors.png")
    report["seconds"]["total"] = time.perf_counter() - start
    report["wall_seconds"] = report["seconds"]["total"]
    atomic_write_text(json.dumps(report, indent=2, default=list) + "\n", args.out / "metrics.json")
    atomic_write_text(results_markdown(report), args.out / "results.md")
    print(results_markdown(report))
    print(f"wrote {args.out} in {report['seconds']['total']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
