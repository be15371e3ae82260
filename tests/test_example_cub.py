"""examples/cub_keypoints.py runs end to end in its quick mode and writes its outputs.

On the CUB annotations of the shared data when they are present, else on the synthetic keypoint
set the script generates itself (so CI without shared data still runs it).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from builders import shared_data_dir

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "cub_keypoints.py"
METHODS_3D = ("rigid (K = 0)", "K = 2", "K = 4", "K = 8")
#: wall-clock limit of a run; generous because the test machine may be shared (the quick mode's
#: own budget is checked on CPU time)
TIMEOUT = 600


def _run(command: list[str]) -> tuple[subprocess.CompletedProcess[str], float]:
    """Run the script; its result and the CPU seconds (user + system) it used."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = subprocess.run(command, capture_output=True, text=True, timeout=TIMEOUT, cwd=ROOT)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return result, cpu


@pytest.mark.slow  # 34 s; test_cub_keypoints_synthetic_fallback smoke-runs the script
def test_cub_keypoints_quick(tmp_path: Path) -> None:
    data = shared_data_dir()
    has_cub = (data / "cub" / "part_locs.txt").is_file()
    out = tmp_path / "cub"
    command = [sys.executable, str(SCRIPT), "--quick", "--threads", "1", "--out", str(out)]
    command += ["--data", str(data)]
    result, cpu = _run(command)
    assert result.returncode == 0, result.stderr
    assert cpu < 60, f"quick mode used {cpu:.1f} CPU seconds"

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["data"] == ("cub" if has_cub else "synthetic")
    assert metrics["quick"] is True
    for key in ("split", "protocol", "fit", "methods", "figures", "wall_seconds", "threads"):
        assert key in metrics, key
    split = metrics["split"]
    assert split["train_images"] + split["test_images"] == split["images"]
    assert split["train_frames_with_flips"] == 2 * split["train_images"]
    assert metrics["protocol"]["queries"] > 0
    expected = {"mean 2D layout", *METHODS_3D}
    if has_cub:
        expected.add("CMR SfM mean shape (rigid)")
    assert set(metrics["methods"]) == expected
    for name, method in metrics["methods"].items():
        for threshold in ("pck@0.1", "pck@0.15"):
            assert 0.0 <= method[threshold] <= 1.0, (name, threshold)
        assert method["pck@0.1"] <= method["pck@0.15"], name
        assert len(method["pck_per_part"]) == 15
    for name in METHODS_3D:
        assert metrics["methods"][name]["converged"] > 0.9, name

    assert (out / "shape_modes.png").stat().st_size > 10_000
    assert metrics["figures"]["shape_modes"]["K"] == 8
    assert "| method |" in (out / "results.md").read_text()


def test_cub_keypoints_synthetic_fallback(tmp_path: Path) -> None:
    """Without CUB files the script falls back to the synthetic keypoints (a tiny run)."""
    out = tmp_path / "synthetic"
    command = [sys.executable, str(SCRIPT), "--quick", "--threads", "1", "--out", str(out)]
    command += ["--data", str(tmp_path / "no_data"), "--modes", "0", "2", "--iterations", "4"]
    result, _ = _run(command)
    assert result.returncode == 0, result.stderr
    assert "using synthetic keypoints" in result.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["data"] == "synthetic"
    assert set(metrics["methods"]) == {"mean 2D layout", "rigid (K = 0)", "K = 2"}
    # the synthetic shapes are 3D and nearly rigid: the 3D models beat the 2D layout
    methods = metrics["methods"]
    assert methods["rigid (K = 0)"]["pck@0.1"] > methods["mean 2D layout"]["pck@0.1"]
    assert (out / "shape_modes.png").is_file()
