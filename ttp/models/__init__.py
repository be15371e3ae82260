"""Encoders, the TTP reconstructor, baselines and trainers (may import every library layer).
Filled by the reconstructor issue.
"""

__all__: list[str] = []
