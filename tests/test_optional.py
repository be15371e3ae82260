"""The core install: every subpackage imports and works without the optional packages, and a
feature whose extra is missing says which extra to install."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from ttp._optional import EXTRAS, require

# A meta-path finder that makes the optional packages look uninstalled.
HIDE = textwrap.dedent(
    """
    import sys
    HIDDEN = {hidden!r}

    class Hide:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in HIDDEN:
                raise ModuleNotFoundError(f"No module named {{name!r}} (hidden)", name=name)

    sys.meta_path.insert(0, Hide())
    """
)


def _run_hidden(code: str) -> subprocess.CompletedProcess:
    hidden = [*sorted(EXTRAS), "skimage"]
    script = HIDE.format(hidden=hidden) + textwrap.dedent(code)
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)


def test_every_subpackage_imports_without_the_extras() -> None:
    result = _run_hidden(
        """
        import importlib, ttp
        for name in ttp.SUBPACKAGES:
            importlib.import_module(f"ttp.{name}")
        import torch
        from ttp.data import SyntheticCategory
        from ttp.models import TTP, ResNet18Encoder
        data = SyntheticCategory("test", size=2, image_size=32, progress=False)
        batch = data.batch(range(2))
        encoder = ResNet18Encoder(out_channels=16, width=4, output_size=2)
        model = TTP(data.template.verts, data.template.faces, num_basis=2, encoder=encoder)
        out = model(batch["image"])
        assert all(torch.isfinite(v).all() for v in vars(out).values() if torch.is_tensor(v))
        assert not any(m in sys.modules for m in HIDDEN), sorted(HIDDEN & set(sys.modules))
        print("ok")
        """
    )
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-3000:]


@pytest.mark.parametrize(
    ("code", "extra"),
    [
        (
            "from ttp.solvers import PoseDeformSolver; PoseDeformSolver(backend='theseus')",
            "theseus",
        ),
        ("from ttp.solvers import PoseSolver; PoseSolver(backend='theseus')", "theseus"),
        (
            "import torch; from ttp.data import write_image_collection as w;"
            "w('/nonexistent', {'image': torch.zeros(1, 3, 4, 4), 'mask': torch.zeros(1, 4, 4)})",
            "images",
        ),
    ],
)
def test_a_missing_extra_is_named(code: str, extra: str) -> None:
    result = _run_hidden(code)
    assert result.returncode != 0
    assert "ImportError" in result.stderr and f'pip install "ttp[{extra}]"' in result.stderr, (
        result.stderr[-2000:]
    )


def test_require_returns_the_module() -> None:
    assert require("cv2", "a test").__name__ == "cv2"
