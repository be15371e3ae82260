"""Evaluation protocols (import ``ttp.geometry``, ``ttp.solvers``, ``ttp.render``; never models
or data). Filled by the metrics issue.
"""

__all__: list[str] = []
