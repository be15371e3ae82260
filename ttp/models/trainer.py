r"""Training TTP and the CMR baseline: the paper's two stages, with exact resume and DDP.

:class:`Trainer` runs :class:`~ttp.models.TrainingObjective` with Adam for
``config.steps`` steps: the first ``config.rigid_steps`` are the rigid warm-up (the template's
pose only: the basis of TTP, the deformation head of CMR get no gradient), the rest add the
deformation. It seeds, shows a tqdm bar, logs every ``log_every`` steps to ``log.csv``, writes
``summary.json`` at the end, and checkpoints atomically to ``checkpoint.pt`` (model,
optimiser, step, sampler position, RNG states), so that a killed run resumes from its last
checkpoint and ends with the same parameters as an uninterrupted one.

Determinism. Every random choice of a step is a function of ``(config.seed, step)``: the
order of the samples (``DistributedSampler`` with ``seed`` and ``set_epoch``) and the
equivariance warps (drawn for the whole global batch from a generator seeded by the step).
Nothing in a step reads the global generators, so resuming needs only the step; their states
are saved and restored all the same. Every computation of a step repeats exactly on the CPU
(the masks' distance fields too: :func:`~ttp.losses.silhouette_distance_field`).

Distributed. Under ``torchrun`` (or with a process group already initialised) the objective
is wrapped in ``DistributedDataParallel`` (``gloo`` on CPU, ``nccl`` on GPU);
``config.batch_size`` is the global batch, split evenly between the processes, each
taking its share of every global batch and of its warps, so that the averaged gradient is the
single-process gradient of the same global batch. Rank 0 alone logs, shows progress and
writes checkpoints; every rank reads the checkpoint on resume.

BatchNorm. Batch statistics are per process under DDP, so a distributed run with
``batchnorm="local"`` (the default) is not the single-process run. ``"sync"`` converts the
model to ``torch.nn.SyncBatchNorm`` (CUDA only); ``"frozen"`` keeps BatchNorm layers in
evaluation mode (their running statistics, which stay at their initial or loaded values;
their affine parameters still learn), which makes any number of processes compute exactly
the same as one.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DistributedSampler

from ttp._io import atomic_save, atomic_write_text
from ttp.losses import random_affine_matrices

from ._runtime import (
    distributed_info,
    init_distributed,
    load_samples,
    rng_state,
    seed_everything,
    set_rng_state,
)
from .objective import TrainingObjective
from .reconstruction import MeshReconstructor
from .train_config import TrainConfig

__all__ = ["TrainResult", "Trainer", "seed_everything"]

CHECKPOINT = "checkpoint.pt"
LOG = "log.csv"
SUMMARY = "summary.json"
#: the log's columns besides the loss terms
_LOG_FIELDS = ("step", "epoch", "stage", "total", "grad_norm", "skipped", "converged", "seconds")
#: config fields that may change between a run and its resumption
_RESUMABLE = ("progress", "log_every", "checkpoint_every")


@dataclass(frozen=True)
class TrainResult:
    """What :meth:`Trainer.fit` returns.

    Attributes:
        step: the step reached.
        seconds: the wall time of this call.
        losses: the last logged row (total, every term, diagnostics), averaged over ranks.
        skipped: steps skipped for a non-finite gradient, in the whole run.
        resumed_from: the step the run resumed from (0 for a fresh run).
    """

    step: int
    seconds: float
    losses: dict[str, float]
    skipped: int
    resumed_from: int


def _freeze_batchnorm(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


class Trainer:
    """Train a :class:`~ttp.models.TTP` or :class:`~ttp.models.CMRBaseline` on a dataset.

    Args:
        model: the model (moved to ``device``).
        dataset: samples as dicts with ``"image"`` (3, H, W), ``"mask"`` (H, W) and, for
            the keypoint term, ``"keypoints"`` (P, 2) NDC and ``"keypoint_visibility"`` (P,)
            (``ttp.data.SyntheticCategory`` and ``ImageCollection`` give these). A
            ``batch(indices)`` method, when present, loads a batch at once. Indexing must be
            deterministic for an exact resume.
        config: the :class:`TrainConfig`.
        output_dir: where the log, summary and checkpoint go; None keeps nothing on disk.
        keypoint_matrix: (P, N) the template's keypoint matrix (the keypoint term).
        keypoint_flip: (P,) the keypoints' horizontal-flip permutation (the keypoint term of
            the flipped copies, with ``weights.camera_flip > 0``).
        device: where to train; None for the model's device (``cuda:LOCAL_RANK`` in a
            distributed run on GPUs).

    Example:
        >>> import trimesh
        >>> from ttp.models import LossWeights, ResNet18Encoder, TTP
        >>> sphere = trimesh.creation.icosphere(subdivisions=1)
        >>> seed_everything(0)
        >>> model = TTP(torch.as_tensor(sphere.vertices, dtype=torch.float32),
        ...             torch.as_tensor(sphere.faces), num_basis=2,
        ...             encoder=ResNet18Encoder(width=4))
        >>> data = [{"image": torch.rand(3, 16, 16), "mask": torch.ones(16, 16)}] * 4
        >>> config = TrainConfig(steps=2, rigid_steps=1, batch_size=2, progress=False,
        ...                      weights=LossWeights.without_keypoints())
        >>> Trainer(model, data, config).fit().step
        2
    """

    def __init__(
        self,
        model: MeshReconstructor,
        dataset: object,
        config: TrainConfig | None = None,
        *,
        output_dir: str | os.PathLike | None = None,
        keypoint_matrix: torch.Tensor | None = None,
        keypoint_flip: torch.Tensor | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(model, MeshReconstructor):
            raise TypeError(f"model: expected a TTP or CMRBaseline, got {type(model).__name__}")
        self.config = TrainConfig() if config is None else config
        if not isinstance(self.config, TrainConfig):
            raise TypeError(f"config: expected a TrainConfig, got {type(self.config).__name__}")
        self.owns_process_group = init_distributed()
        self.rank, self.world_size = distributed_info()
        cfg = self.config
        if cfg.batch_size % self.world_size:
            raise ValueError(
                f"batch_size: expected a multiple of the {self.world_size} processes, "
                f"got {cfg.batch_size}"
            )
        self.local_batch = cfg.batch_size // self.world_size
        self.dataset = dataset
        self.batches_per_epoch = len(dataset) // cfg.batch_size
        if self.batches_per_epoch < 1:
            raise ValueError(
                f"dataset: expected at least batch_size={cfg.batch_size} samples, "
                f"got {len(dataset)}"
            )
        if device is None:
            if self.world_size > 1 and torch.cuda.is_available():
                device = torch.device("cuda", torch.cuda.current_device())
            else:
                device = model.template_init.device
        self.device = torch.device(device)
        if cfg.batchnorm == "sync" and self.device.type != "cuda":
            raise ValueError(
                "batchnorm: 'sync' (SyncBatchNorm) needs CUDA; use 'frozen' or 'local' on "
                f"{self.device.type}"
            )
        seed_everything(cfg.seed)
        if cfg.batchnorm == "sync":
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        self.model = model.to(self.device)
        self.dtype = self.model.template_init.dtype
        self.objective = TrainingObjective(
            self.model,
            cfg.weights,
            keypoint_matrix=keypoint_matrix,
            keypoint_flip=keypoint_flip,
            render_size=cfg.render_size,
            sigma=cfg.sigma,
        ).to(self.device)
        shape_names = {"template", "basis"}
        shape = [p for n, p in self.model.named_parameters() if n in shape_names]
        network = [p for n, p in self.model.named_parameters() if n not in shape_names]
        # "initial_lr" (torch's scheduler key) is the rate the schedule scales
        groups = [{"params": network, "lr": cfg.lr, "initial_lr": cfg.lr}]
        if shape:
            groups.append({"params": shape, "lr": cfg.shape_lr, "initial_lr": cfg.shape_lr})
        self.optimizer = torch.optim.Adam(groups, betas=cfg.betas)
        self.parameters = network + shape
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            device_ids = [self.device.index] if self.device.type == "cuda" else None
            self.engine: nn.Module = DistributedDataParallel(
                self.objective, device_ids=device_ids, find_unused_parameters=True
            )
        else:
            self.engine = self.objective
        self.output_dir = None if output_dir is None else Path(output_dir)
        if self.output_dir is not None and self.rank == 0:
            self.output_dir.mkdir(parents=True, exist_ok=True)
        self.step = 0
        self.skipped = 0
        self._epoch_indices: tuple[int, list[int]] | None = None

    # ------------------------------------------------------------------ data and randomness

    def sampler_position(self, step: int) -> tuple[int, int]:
        """``(epoch, batch)``: where global batch ``step`` lies in the epochs."""
        return divmod(step, self.batches_per_epoch)

    def batch_indices(self, step: int) -> list[int]:
        """The dataset indices of this process's share of global batch ``step``.

        ``DistributedSampler`` (shuffled, ``seed``, ``set_epoch(epoch)``, last partial batch
        dropped) splits each epoch's permutation between the ranks; this process's batch is
        its ``batch``-th run of ``batch_size / world_size`` indices. The union over the ranks
        is the single-process batch.
        """
        epoch, position = self.sampler_position(step)
        if self._epoch_indices is None or self._epoch_indices[0] != epoch:
            sampler = DistributedSampler(
                self.dataset,
                num_replicas=self.world_size,
                rank=self.rank,
                shuffle=True,
                seed=self.config.seed,
                drop_last=True,
            )
            sampler.set_epoch(epoch)
            self._epoch_indices = (epoch, list(sampler))
        indices = self._epoch_indices[1]
        b = self.local_batch
        return indices[position * b : (position + 1) * b]

    def warps(self, step: int, height: int, width: int) -> torch.Tensor:
        """This process's equivariance warps for global batch ``step``.

        Drawn for the whole global batch (and its flipped copies) from a generator seeded by
        ``(seed, step)``, then this process's samples taken, in the order of
        :meth:`batch_indices` (global position ``i * world_size + rank``).
        """
        cfg = self.config
        copies = 2 if cfg.stage_weights(step).camera_flip > 0 else 1
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        warps = random_affine_matrices(
            copies * cfg.batch_size,
            height,
            width,
            scale=cfg.warps.scale,
            degrees=cfg.warps.degrees,
            translate=cfg.warps.translate,
            generator=generator,
        ).view(copies, cfg.batch_size, 3, 3)
        mine = warps[:, self.rank :: self.world_size].reshape(-1, 3, 3)
        return mine.to(dtype=self.dtype, device=self.device)

    def load_batch(self, step: int) -> dict[str, torch.Tensor]:
        """This process's share of global batch ``step``, on the device, floats in the model's
        dtype."""
        batch = load_samples(self.dataset, self.batch_indices(step))
        out = {}
        for key, value in batch.items():
            if isinstance(value, torch.Tensor):
                dtype = self.dtype if value.is_floating_point() else None
                value = value.to(device=self.device, dtype=dtype)
            out[key] = value
        return out

    # ------------------------------------------------------------------ checkpoints

    @property
    def checkpoint_path(self) -> Path | None:
        """``output_dir / "checkpoint.pt"``, or None without an output directory."""
        return None if self.output_dir is None else self.output_dir / CHECKPOINT

    def state_dict(self) -> dict[str, object]:
        """Everything a resume needs: model, optimiser, step, sampler position, RNG states."""
        epoch, position = self.sampler_position(self.step)
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "skipped": self.skipped,
            "sampler": {"epoch": epoch, "batch": position},
            "rng": rng_state(),
            "config": self.config.as_dict(),
            "world_size": self.world_size,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore :meth:`state_dict` (the config must agree but for logging and progress)."""
        saved = dict(state["config"])
        current = self.config.as_dict()
        for name in _RESUMABLE:
            saved.pop(name, None)
            current.pop(name, None)
        if saved != current:
            changed = sorted(k for k in current if saved.get(k) != current[k])
            raise ValueError(f"config: the checkpoint was written with other settings: {changed}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.skipped = int(state["skipped"])
        set_rng_state(state["rng"])

    def save_checkpoint(self) -> None:
        """Write the checkpoint atomically (rank 0; the other ranks wait for it)."""
        if self.checkpoint_path is None:
            return
        if self.rank == 0:
            atomic_save(self.state_dict(), self.checkpoint_path)
        if self.world_size > 1:
            dist.barrier()

    def resume(self) -> bool:
        """Load the checkpoint of ``output_dir`` if there is one; whether one was loaded."""
        path = self.checkpoint_path
        if path is None or not path.is_file():
            return False
        try:
            state = torch.load(path, map_location=self.device, weights_only=True)
        except Exception as error:  # truncated or foreign files fail in zipfile or the unpickler
            raise ValueError(
                f"{path}: not a readable checkpoint ({type(error).__name__}); delete it to "
                "train from the start"
            ) from None
        self.load_state_dict(state)
        if self.rank == 0:
            self._truncate_log(self.step)
        return True

    # ------------------------------------------------------------------ logging

    def _fields(self) -> list[str]:
        terms = list(self.config.weights.as_dict())
        return [*_LOG_FIELDS[:4], *terms, *_LOG_FIELDS[4:]]

    def _truncate_log(self, step: int) -> None:
        """Drop logged rows after ``step`` (written before a kill, after the checkpoint)."""
        path = self.output_dir / LOG
        if not path.is_file():
            return
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self._fields())
            writer.writeheader()
            writer.writerows(rows)

    def _write_row(self, row: dict[str, float]) -> None:
        if self.output_dir is None or self.rank != 0:
            return
        path = self.output_dir / LOG
        new = not path.is_file()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self._fields(), extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def _reduce(self, values: dict[str, torch.Tensor]) -> dict[str, float]:
        """The mean over the ranks of each value (every rank must call it at the same step)."""
        names = sorted(values)
        stacked = torch.stack([values[n].detach().to(torch.float64) for n in names])
        if self.world_size > 1:
            stacked = stacked.to(self.device)
            dist.all_reduce(stacked)
            stacked = stacked / self.world_size
        return dict(zip(names, stacked.tolist(), strict=True))

    # ------------------------------------------------------------------ training

    def train_step(self) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """One optimiser step at ``self.step``; returns ``(total, terms, gradient norm)``."""
        cfg = self.config
        batch = self.load_batch(self.step)
        height, width = batch["image"].shape[-2:]
        weights = cfg.stage_weights(self.step)
        warps = self.warps(self.step, height, width) if weights.equivariance > 0 else None
        self.model.train()
        if cfg.batchnorm == "frozen":
            _freeze_batchnorm(self.model)
        self.optimizer.zero_grad(set_to_none=True)
        deform = self.step >= cfg.rigid_steps
        total, terms = self.engine(batch, deform=deform, warps=warps, weights=weights)
        total.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.parameters, cfg.max_grad_norm)
        if bool(torch.isfinite(norm)):
            factor = cfg.lr_factor(self.step)
            for group in self.optimizer.param_groups:
                group["lr"] = group["initial_lr"] * factor
            self.optimizer.step()
        else:
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped += 1
        self.step += 1
        return total, terms, norm

    def fit(self, *, resume: bool = True, until: int | None = None) -> TrainResult:
        """Train to ``config.steps`` (or to step ``until``), resuming from the checkpoint.

        Args:
            resume: continue from ``output_dir``'s checkpoint when there is one (a trainer
                that has already stepped just continues).
            until: stop after this step (a run cut short, to be resumed later).

        Returns:
            The :class:`TrainResult`.
        """
        from tqdm.auto import tqdm

        cfg = self.config
        start_time = time.perf_counter()
        if resume and self.step == 0:
            self.resume()
        resumed_from = self.step
        end = cfg.steps if until is None else min(until, cfg.steps)
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            desc=type(self.model).__name__,
            disable=not (cfg.progress and self.rank == 0),
            dynamic_ncols=True,
        )
        last: dict[str, float] = {}
        try:
            while self.step < end:
                total, terms, norm = self.train_step()
                step = self.step
                if step % cfg.log_every == 0 or step == cfg.steps:
                    values = {"total": total, "grad_norm": norm, **terms}
                    last = self._reduce(values)
                    epoch, _ = self.sampler_position(step - 1)
                    last.update(
                        step=step,
                        epoch=epoch,
                        stage=2 if step > cfg.rigid_steps else 1,
                        skipped=self.skipped,
                        seconds=time.perf_counter() - start_time,
                    )
                    self._write_row(last)
                    bar.set_postfix(loss=f"{last['total']:.4f}", refresh=False)
                if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                    self.save_checkpoint()
                bar.update(1)
        finally:
            bar.close()
        seconds = time.perf_counter() - start_time
        summary_path = None if self.output_dir is None else self.output_dir / SUMMARY
        if self.step == resumed_from and summary_path is not None and summary_path.is_file():
            # nothing left to train (a finished run started again): report its last row
            last = json.loads(summary_path.read_text()).get("final", {})
        elif self.step == cfg.steps and summary_path is not None and self.rank == 0:
            summary = {
                "config": cfg.as_dict(),
                "model": type(self.model).__name__,
                "world_size": self.world_size,
                "step": self.step,
                "skipped": self.skipped,
                "resumed_from": resumed_from,
                "seconds": seconds,
                "final": last,
            }
            atomic_write_text(json.dumps(summary, indent=2), summary_path)
        return TrainResult(self.step, seconds, last, self.skipped, resumed_from)

    def close(self) -> None:
        """Destroy the process group if this trainer created it."""
        if self.owns_process_group and dist.is_initialized():
            dist.destroy_process_group()
            self.owns_process_group = False
