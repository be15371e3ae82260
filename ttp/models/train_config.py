"""What a training run does: :class:`TrainConfig`, with the recipes of the paper and of
quick CPU runs."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace

from ttp.geometry.validation import check_choice

from .evaluation import EVAL_SIGMA
from .objective import EquivarianceWarps, LossWeights
from .reconstruction import _check_sigma

__all__ = ["BATCHNORM", "SCHEDULES", "TrainConfig"]

BATCHNORM = ("local", "sync", "frozen")
SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """What a training run does.

    Attributes:
        steps: optimiser steps in all.
        rigid_steps: steps of the first (rigid) stage; 0 skips it.
        batch_size: the global batch (split between the processes of a distributed run).
        lr: Adam's learning rate for the network.
        shape_lr: Adam's learning rate for the template and the basis (TTP used 1e-2 for the
            basis, 100 times its network's 1e-4).
        betas: Adam's betas.
        schedule: the learning-rate schedule, ``"constant"`` or ``"cosine"`` (each rate
            follows half a cosine from its value to 0 at step ``steps``, after a linear
            warm-up over the first ``warmup_steps``).
        warmup_steps: steps of the linear warm-up of the ``"cosine"`` schedule (at most
            ``steps``; 0 with ``"constant"``).
        max_grad_norm: gradients are clipped to this total norm (``inf``: not clipped); a
            step whose gradient norm is not finite is skipped (and counted).
        seed: the seed of everything random in the run.
        weights: the :class:`~ttp.models.LossWeights`.
        rigid_weights: the weights of the first stage; None for ``weights`` (the original
            recipe uses the same terms in both stages, but in short runs from scratch the
            texture and visibility terms are better left to the second).
        warps: the ranges of the equivariance warps.
        render_size: the size of the training renders; None for the image size.
        sigma: the sharpness of the training silhouettes, squared NDC units; None for
            :func:`~ttp.models.silhouette_sigma` of the render size (0.4 squared pixels).
        batchnorm: ``"local"``, ``"sync"`` or ``"frozen"`` (see the module docstring).
        log_every: log every this many steps (and at the last step).
        checkpoint_every: checkpoint every this many steps (and at the last step), when the
            trainer has an output directory.
        progress: show a tqdm progress bar (rank 0).

    Example:
        >>> config = TrainConfig(steps=300, rigid_steps=100, batch_size=32)
        >>> config.replace(steps=10).steps
        10
    """

    steps: int = 300
    rigid_steps: int = 100
    batch_size: int = 32
    lr: float = 1e-3
    shape_lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    schedule: str = "constant"
    warmup_steps: int = 0
    max_grad_norm: float = 10.0
    seed: int = 0
    weights: LossWeights = field(default_factory=LossWeights)
    rigid_weights: LossWeights | None = None
    warps: EquivarianceWarps = field(default_factory=EquivarianceWarps)
    render_size: int | None = None
    sigma: float | None = None
    batchnorm: str = "local"
    log_every: int = 10
    checkpoint_every: int = 100
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        for name in ("rigid_steps", "seed", "warmup_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name}: expected a non-negative int, got {value!r}")
        for name in ("lr", "shape_lr", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive number, got {getattr(self, name)!r}")
        _check_sigma(self.sigma)
        if not isinstance(self.weights, LossWeights):
            raise TypeError(f"weights: expected LossWeights, got {type(self.weights).__name__}")
        if self.rigid_weights is not None and not isinstance(self.rigid_weights, LossWeights):
            raise TypeError(
                f"rigid_weights: expected LossWeights or None, got "
                f"{type(self.rigid_weights).__name__}"
            )
        if not isinstance(self.warps, EquivarianceWarps):
            raise TypeError(f"warps: expected EquivarianceWarps, got {type(self.warps).__name__}")
        check_choice(self.batchnorm, "batchnorm", BATCHNORM)
        check_choice(self.schedule, "schedule", SCHEDULES)
        if self.warmup_steps > self.steps:
            raise ValueError(
                f"warmup_steps: expected at most steps={self.steps}, got {self.warmup_steps}"
            )
        if self.warmup_steps and self.schedule == "constant":
            raise ValueError(
                f"warmup_steps: the constant schedule has no warm-up, got {self.warmup_steps}"
            )
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))

    @classmethod
    def quick(cls, *, keypoints: bool = True, **changes: object) -> TrainConfig:
        """The configuration measured for quick CPU runs (minutes per model).

        200 steps (80 rigid) of batches of 16, renders at the image size with the mask IoU's
        sharpness (``sigma=EVAL_SIGMA``; at 64 px this raised the test mask IoU by 0.05
        over renders at 32 px and 0.4 squared pixels, on two seeds), and the recipe's weights
        changed where short runs from a random encoder measured a cost: no texture,
        visibility, camera-flip and equivariance terms, a keypoint weight of 5 rather than 12,
        and (with keypoints) the keypoint term on the regressed points too
        (``point_keypoints=5``); the template and the basis learn at ``shape_lr=1e-4``, a
        tenth of the network's rate. The figures (synthetic birds at 64 px, width-16
        encoder, test split) are in the docs' reproduction page: the texture and visibility
        terms held the pose back (test mask IoU 0.46 with them in the second stage, 0.60
        without, at the softer IoU protocol of that time), a keypoint weight of 12 pulled the
        silhouette off, the equivariance term cost 27 % of a step and did not help in 600
        steps (median rotation error 46.5 degrees with it, 40.8 without), the camera-flip
        term doubles the cost of a step, and at the network's rate the template and the
        basis bent to absorb the early pose errors (aligned vertex error 0.116 after 1200
        steps at 1e-3, 0.086 after 1000 steps at 1e-4).

        Args:
            keypoints: keep the keypoint terms (the "kp" setting) or not ("nokp").
            changes: other fields to change.

        Returns:
            The configuration.

        Example:
            >>> TrainConfig.quick(keypoints=False).weights.keypoints
            0.0
        """
        off = {"texture": 0.0, "visibility": 0.0, "camera_flip": 0.0, "equivariance": 0.0}
        if keypoints:
            weights = LossWeights(**off, keypoints=5.0, point_keypoints=5.0)
        else:
            weights = LossWeights.without_keypoints(**off)
        base = {
            "steps": 200,
            "rigid_steps": 80,
            "batch_size": 16,
            "render_size": None,
            "sigma": EVAL_SIGMA,
            "shape_lr": 1e-4,
            "weights": weights,
        }
        return cls(**{**base, **changes})

    def stage_weights(self, step: int) -> LossWeights:
        """The loss weights of global batch ``step`` (``rigid_weights`` in the first stage)."""
        if step < self.rigid_steps and self.rigid_weights is not None:
            return self.rigid_weights
        return self.weights

    def lr_factor(self, step: int) -> float:
        """The factor of every learning rate at global batch ``step`` (see ``schedule``).

        Args:
            step: the global batch, a non-negative int.

        Returns:
            The factor, in [0, 1].
        """
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise ValueError(f"step: expected a non-negative int, got {step!r}")
        if self.schedule == "constant":
            return 1.0
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        span = max(self.steps - self.warmup_steps, 1)
        return 0.5 * (1.0 + math.cos(math.pi * (step - self.warmup_steps) / span))

    def replace(self, **changes: object) -> TrainConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, object]:
        """The config as plain data (for the logs and the checkpoint)."""
        return json.loads(json.dumps(asdict(self)))
