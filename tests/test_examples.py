"""The example scripts run end to end at tiny sizes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_demo_geometry(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "demo_geometry.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["template"]["verts"] == 642
    assert report["loop_subdivision"]["faces"] == 4 * report["template"]["faces"]
    assert report["template"]["outward_normals_fraction"] == 1.0
    assert report["camera"]["mirror_max_error"] < 1e-12
    assert report["so3"]["float64"]["max_roundtrip_error"] < 1e-12
    assert all(v["gradients_finite"] for v in report["so3"].values())
    assert (out / "views.png").stat().st_size > 0
