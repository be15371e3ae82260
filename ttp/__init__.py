"""ttp: differentiable geometry components for correspondence-driven monocular 3D
reconstruction.

Import the subpackages you need (``from ttp.solvers import PoseDeformSolver``); importing
``ttp`` itself loads none of them. ``ttp.__version__`` (or ``python -m ttp --version``) gives
the installed version.
"""

__version__ = "0.1.0.dev0"

SUBPACKAGES = ("geometry", "solvers", "render", "losses", "metrics", "nrsfm", "models", "data")

__all__ = ["SUBPACKAGES", "__version__"]
