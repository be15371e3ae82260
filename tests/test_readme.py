"""The README's Python snippets run as written (one thread, fixed seed)."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_python_snippets_run() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    assert blocks, "the README has no Python snippet"
    torch.manual_seed(0)
    for block in blocks:
        namespace: dict[str, object] = {}
        exec(compile(block, str(README), "exec"), namespace)
        if "out" in namespace and "truth" in namespace:  # the solver snippet: what it claims
            out, truth = namespace["out"], namespace["truth"]
            error = namespace["geodesic_distance"](out.rotation, truth.rotation).rad2deg()
            assert (error < 1.0).all() and out.converged.all()
