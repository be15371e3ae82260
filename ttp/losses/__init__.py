"""Training objectives (import ``ttp.geometry``, ``ttp.solvers``, ``ttp.render``; never models
or data). Filled by the losses issue.
"""

__all__: list[str] = []
