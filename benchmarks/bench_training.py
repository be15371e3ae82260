r"""One training step of TTP in the quick reproduction's configuration, and where its time goes.

The model and the data are those of ``examples/reproduce_ttp.py --quick``: synthetic birds at
64 x 64 on the 162-vertex bird (subdivisions 2), a width-16 ResNet-18 encoder, the soft-argmax
head, K = 8 modes, the alternation with four training rounds (the paper's) and with one (the
quick reproduction's, ``TTP(training_solver=...)``), renders at 64 px (the image size) with
the mask IoU's sharpness (``TrainConfig.quick``'s ``sigma``), batches of 16 and
:meth:`TrainConfig.quick <ttp.models.TrainConfig.quick>`'s loss weights with keypoints, in
the second (deformation) stage; float32, the machine's torch threads.

``test_train_step`` times :meth:`Trainer.train_step <ttp.models.Trainer.train_step>` (batch
loading, forward, backward, gradient clipping, Adam) with pytest-benchmark, then profiles
``PROFILED_STEPS`` more steps with ``torch.profiler`` ranges around each part, and records in
``extra_info``: ``images_per_second`` (batch size over the median step) and ``share``, the
fraction of the profiled wall time spent in each part: batch loading, the encoder, the head,
the solve, the renders, each loss term's forward, the backward pass (what the step spends
outside every other part: autograd through all of them), gradient clipping and the
optimiser. ``python benchmarks/bench_training.py results/bench_training.json`` prints them.

``TTP_BENCH_SMOKE=1``: width 4, K = 2, batches of 2, renders at 16 px, one profiled step.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from ttp.data import SyntheticCategory, bird_template
from ttp.models import TTP, ResNet18Encoder, TrainConfig, Trainer
from ttp.models.objective import TERMS, TrainingObjective
from ttp.solvers import PoseDeformSolver

SMOKE = os.environ.get("TTP_BENCH_SMOKE", "0") not in ("", "0")
WIDTH = 4 if SMOKE else 16
MODES = 2 if SMOKE else 8
BATCH = 2 if SMOKE else 16
RENDER = 16 if SMOKE else 64
IMAGES = 4 if SMOKE else 64
PROFILED_STEPS = 1 if SMOKE else 10


def _trainer(cache: Path, rounds: int) -> Trainer:
    template = bird_template(2)
    data = SyntheticCategory(
        "train", size=IMAGES, image_size=64, template=template, seed=0, cache_dir=cache
    )
    torch.manual_seed(0)
    model = TTP(
        data.template.verts,
        data.template.faces,
        num_basis=MODES,
        encoder=ResNet18Encoder(width=WIDTH),
        head="soft_argmax",
        training_solver=None  # the default: four rounds
        if rounds == 4
        else PoseDeformSolver(n_iters=rounds, gamma=1e-2, method="alternate", check_values=False),
    )
    config = TrainConfig.quick(
        keypoints=True,
        steps=10_000,
        rigid_steps=0,  # the deformation stage: every term of the quick recipe
        batch_size=BATCH,
        render_size=RENDER,
        seed=0,
        progress=False,
    )
    return Trainer(
        model,
        data,
        config,
        keypoint_matrix=data.template.keypoints,
        keypoint_flip=data.template.keypoint_flip,
    )


def _ranges(trainer: Trainer) -> list[tuple[object, str, str]]:
    """``(owner, attribute, label)`` of every part to time, wrapped by :func:`_wrapped`."""
    model = trainer.model
    parts = [
        (trainer, "load_batch", "batch loading"),
        (model.encoder, "trunk_features", "encoder"),
        (model.head, "forward", "head"),
        (model.training_solver or model.solver, "forward", "solve"),
        (model, "render", "renders"),
        (torch.nn.utils, "clip_grad_norm_", "gradient clipping"),
        (trainer.optimizer, "step", "optimiser"),
    ]
    weights = trainer.config.weights
    for name in TERMS:
        if getattr(weights, name) > 0:
            parts.append((TrainingObjective, f"{name}_term", f"loss: {name}"))
    return parts


class _Wrapped:
    """Wraps each part in a ``torch.profiler.record_function`` range while in use."""

    def __init__(self, parts: list[tuple[object, str, str]]) -> None:
        self.parts = parts
        self.saved: list[tuple[object, str, object]] = []

    def __enter__(self) -> _Wrapped:
        for owner, attribute, label in self.parts:
            original = getattr(owner, attribute)
            self.saved.append((owner, attribute, original))

            def timed(*args, _original=original, _label=label, **kwargs):
                with torch.profiler.record_function(f"part: {_label}"):
                    return _original(*args, **kwargs)

            setattr(owner, attribute, functools.wraps(original)(timed))
        return self

    def __exit__(self, *exc) -> None:
        for owner, attribute, original in reversed(self.saved):
            if isinstance(owner, type) or owner is torch.nn.utils:
                setattr(owner, attribute, original)
            else:  # an instance attribute shadowing the class's method: remove it
                delattr(owner, attribute)
        self.saved.clear()


def profile_shares(trainer: Trainer, steps: int) -> dict[str, float]:
    """The share of the wall time of ``steps`` training steps spent in each part; the
    remainder is the backward pass (and a little bookkeeping)."""
    from torch.profiler import ProfilerActivity, profile

    with _Wrapped(_ranges(trainer)), profile(activities=[ProfilerActivity.CPU]) as prof:
        with torch.profiler.record_function("part: step"):
            for _ in range(steps):
                trainer.train_step()
    totals: dict[str, float] = {}
    for event in prof.events():
        if event.name.startswith("part: "):
            label = event.name.removeprefix("part: ")
            totals[label] = totals.get(label, 0.0) + event.cpu_time_total
    step = totals.pop("step")
    # the terms run inside no other part; the renders and the solve inside none of the others
    shares = {label: value / step for label, value in totals.items()}
    shares["backward and the rest"] = 1.0 - sum(shares.values())
    return shares


@pytest.fixture(scope="module", params=[4, 1], ids=["4 rounds", "1 round"])
def trainer(request):
    with tempfile.TemporaryDirectory() as cache:
        yield _trainer(Path(cache), request.param)


def test_train_step(benchmark, trainer: Trainer) -> None:
    rounds = 4 if trainer.model.training_solver is None else trainer.model.training_solver.n_iters
    benchmark.group = f"ttp train step (quick, {rounds} round{'s' if rounds > 1 else ''})"
    benchmark.extra_info.update(
        impl="ttp",
        rounds=rounds,
        batch=BATCH,
        width=WIDTH,
        num_modes=MODES,
        render_size=RENDER,
        sigma=trainer.config.sigma,
        threads=torch.get_num_threads(),
    )
    for _ in range(0 if SMOKE else 3):  # warm-up: allocator, first-call caches
        trainer.train_step()
    benchmark.pedantic(trainer.train_step, rounds=1 if SMOKE else 15, iterations=1)
    if benchmark.stats is not None:  # None under --benchmark-disable (the CI smoke run)
        benchmark.extra_info["images_per_second"] = BATCH / benchmark.stats.stats.median
    benchmark.extra_info["share"] = profile_shares(trainer, PROFILED_STEPS)


def format_shares(report: dict) -> str:
    """Each benchmark's median step, images per second and the share of each part."""
    lines = []
    for entry in report["benchmarks"]:
        info = entry["extra_info"]
        lines.append(
            f"{entry['group']}: median {entry['stats']['median'] * 1e3:.1f} ms per step of "
            f"{info['batch']}, {info['images_per_second']:.1f} images/s, "
            f"{info['threads']} threads"
        )
        for label, share in sorted(info["share"].items(), key=lambda kv: -kv[1]):
            lines.append(f"  {label:<24}{100 * share:6.1f} %")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} results/bench_training.json")
    print(format_shares(json.loads(Path(sys.argv[1]).read_text())))
