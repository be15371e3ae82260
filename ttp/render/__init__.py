"""A differentiable rasteriser in pure PyTorch (imports only ``ttp.geometry``).

Rasterisation, soft silhouettes, vertex visibility and attribute interpolation arrive with
the rendering issue; the package exists now so that the layering is fixed.
"""

__all__: list[str] = []
