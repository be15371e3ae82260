"""Models built on the library's layers (may import every layer below them).

- :class:`TTP`: the To The Point reconstructor (regressed points and visibilities, the pose
  and deformation solve inside the forward) and :class:`CMRBaseline`, the camera-and-shape
  regression it is compared with; both return a :class:`Reconstruction`.
- :class:`Trainer` with :class:`TrainConfig` and :class:`LossWeights`: the paper's two-stage
  training, exact resumption, and DistributedDataParallel under ``torchrun``;
  :func:`evaluate` gives the test metrics.
- :class:`ResNet18Encoder`: the image encoder; :class:`SoftArgmaxPointHead`, TTP's optional
  spatial head.
- :func:`atomic_save`, :func:`atomic_write_text`, :func:`atomic_write`,
  :func:`atomic_save_figure`: files written so that a killed process leaves the old file or
  the new one, never half of one; :func:`check_writable_directory` fails before any work.

The NR-SfM shape model and its fit, which the category keypoint example uses, live in
:mod:`ttp.nrsfm`.

Example:
    >>> from ttp.models import LossWeights
    >>> LossWeights().keypoints, LossWeights.without_keypoints().keypoints
    (12.0, 0.0)
"""

from ttp._io import (
    atomic_save,
    atomic_save_figure,
    atomic_write,
    atomic_write_text,
    check_writable_directory,
)

from .cmr import CMRBaseline
from .encoder import ResNet18Encoder
from .evaluation import (
    EVAL_SIGMA,
    METRICS,
    evaluate,
    per_image_metrics,
    shape_error_sources,
    summarize,
)
from .heads import SoftArgmaxPointHead
from .multiplex import CameraMultiplex, MultiplexFit, multiplex_keypoints
from .objective import TERMS, EquivarianceWarps, LossWeights, TrainingObjective, TrainingStep
from .reconstruction import (
    MeshReconstructor,
    Reconstruction,
    Renders,
    canonical_view,
    render_reconstruction,
    silhouette_sigma,
)
from .train_config import TrainConfig
from .trainer import Trainer, TrainResult, seed_everything
from .ttp_model import TTP

__all__ = [
    "EVAL_SIGMA",
    "METRICS",
    "TERMS",
    "TTP",
    "CMRBaseline",
    "CameraMultiplex",
    "EquivarianceWarps",
    "LossWeights",
    "MeshReconstructor",
    "MultiplexFit",
    "Reconstruction",
    "Renders",
    "ResNet18Encoder",
    "SoftArgmaxPointHead",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "TrainingObjective",
    "TrainingStep",
    "atomic_save",
    "atomic_save_figure",
    "atomic_write",
    "atomic_write_text",
    "canonical_view",
    "check_writable_directory",
    "evaluate",
    "multiplex_keypoints",
    "per_image_metrics",
    "render_reconstruction",
    "seed_everything",
    "shape_error_sources",
    "silhouette_sigma",
    "summarize",
]
