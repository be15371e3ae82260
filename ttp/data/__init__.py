"""Datasets: the synthetic category generator and image collections on disk (may import every
library layer but models). Filled by the reconstructor issue.
"""

__all__: list[str] = []
