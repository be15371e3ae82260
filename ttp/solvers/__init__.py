"""Differentiable pose and deformation solvers (imports only ``ttp.geometry``).

The weak-perspective pose solver, the ridge deformation solver and ``PoseDeformSolver``
arrive with the solvers issue; the package exists now so that the layering is fixed.
"""

__all__: list[str] = []
