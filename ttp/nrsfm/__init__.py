r"""Non-rigid structure from motion: shapes and cameras from 2D tracks, and the deformable
shape model that TTP-style category models reuse.

:func:`fit` ``(tracks, k=None, visibility=None)`` is the method with its defaults; the
pieces it composes are public too, for users who build their own.

The model is a template :math:`T` ``(P, 3)`` and a basis of :math:`K` modes :math:`B`
``(K, P, 3)``; every image (frame, instance) :math:`f` sees the shape
:math:`X_f = T + \sum_k c_{fk} B_k` through its own weak-perspective camera,
:math:`u_{fi} = s_f (R_f X_{fi})_{xy} + t_f`.

- :func:`rigid_factorization`: cameras and a rigid shape by factorisation with missing data.
- :func:`prior_free_shapes`: for given cameras, the shapes of least nuclear norm that
  reproduce the tracks (Dai, Li & He's prior-free method).
- :func:`choose_num_modes`: K from the spectrum of a set of shapes.
- :class:`DeformableShapeModel`: template and basis as parameters, with the gauge fixed; its
  ``solve(points2d, visibility)`` gives every image's camera and coefficients through
  :class:`~ttp.solvers.PoseDeformSolver`.
- :func:`fit_shape_model`: learns template and basis for a set of 2D tracks or keypoints by
  gradient descent through the solve.
- :func:`object_frame_shapes` and :func:`camera_frame_shapes`: the reconstruction of a solve
  in the units of the image points.
- :func:`robust_object_frame`: every frame's shape rotated into the frame in which most
  points move least (the frame of :func:`fit`'s shapes).
"""

from .factorization import RigidFactorization, rigid_factorization
from .fitting import FitHistory, fit_shape_model
from .frame import ObjectFrame, robust_object_frame
from .model import DeformableShapeModel, camera_frame_shapes, object_frame_shapes
from .pipeline import NRSfMResult, choose_num_modes, fit
from .prior_free import PriorFreeShapes, prior_free_shapes

__all__ = [
    "DeformableShapeModel",
    "FitHistory",
    "NRSfMResult",
    "ObjectFrame",
    "PriorFreeShapes",
    "RigidFactorization",
    "camera_frame_shapes",
    "choose_num_modes",
    "fit",
    "fit_shape_model",
    "object_frame_shapes",
    "prior_free_shapes",
    "rigid_factorization",
    "robust_object_frame",
]
