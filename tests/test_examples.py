"""The example scripts run end to end at tiny sizes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_fit_camera_small(tmp_path: Path) -> None:
    out = tmp_path / "fit"
    command = [sys.executable, str(ROOT / "examples" / "fit_camera.py"), "--out", str(out)]
    result = subprocess.run(
        [*command, "--size", "48", "--iterations", "30", "--threads", "1"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iterations"] == len(metrics["history"]) <= 30
    assert metrics["final_iou"] > metrics["start_iou"]  # the descent moves the camera the right way
    assert 0.2 < metrics["coverage"] < 0.4 and metrics["seconds_per_iteration_median"] > 0
    assert (out / "fit.png").stat().st_size > 0


def test_reproduce_ttp_tiny(tmp_path: Path) -> None:
    """The main job end to end at a size of seconds: every output the README promises."""
    out = tmp_path / "ttp"
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "reproduce_ttp.py"), "--tiny", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((out / "metrics.json").read_text())
    expected = {"ttp_kp", "ttp_nokp", "ttp_rigid_kp", "ttp_rigid_nokp", "cmr_kp", "cmr_nokp"}
    assert set(report["methods"]) == expected | {"oracle_camera", "ttp_joint_kp"}
    keys = {"mask_iou", "pck_0.1", "pck_0.15", "rotation_error_deg", "vertex_error"}
    keys |= {"rotation_error_median_deg"}
    for metrics in (*report["methods"].values(), *report["iterations"].values()):
        assert keys <= set(metrics)
        assert 0 <= metrics["mask_iou"] <= 1 and 0 <= metrics["pck_0.1"] <= metrics["pck_0.15"] <= 1
        assert 0 <= metrics["rotation_error_median_deg"] <= 180
    rounds = [f"alternate, {n} round{'s' if n > 1 else ''}" for n in range(1, 5)]
    assert list(report["iterations"]) == [*rounds, "joint"]
    # K = 0 and K = 4 are the rigid and the main run; only K = 2 trains anew
    assert sorted(report["basis"]) == ["0", "2", "4"]
    assert report["basis"]["4"] == report["methods"]["ttp_kp"]
    assert report["basis"]["0"] == report["methods"]["ttp_rigid_kp"]
    # Table 4's "the model" row is Table 1's vertex error, solved again
    shape = report["shape"]
    assert len(shape) == 6 and all(0 < row["vertex_error"] < 1 for row in shape.values())
    model_row = shape["learned basis, regressed points (the model)"]["vertex_error"]
    assert abs(model_row - report["methods"]["ttp_kp"]["vertex_error"]) < 1e-4
    assert "ttp_kp_basis2" in report["seconds"] and "ttp_kp_basis4" not in report["seconds"]
    assert report["mode"] == "tiny" and report["seed"] == 0 and report["wall_seconds"] > 0
    for name, row in report["methods"].items():  # each run's row, written as it ended
        assert json.loads((out / "runs" / name / "metrics.json").read_text()) == row
    # the keypoint-free rows trained on the camera multiplex's keypoints (the default)
    multiplex = report["multiplex"]
    assert 0 <= multiplex["rotation_error_median_deg"] <= 180
    assert 0 <= multiplex["twin_fraction"] <= 1
    assert list((out / "data").glob("multiplex-bird-train-*.pt"))
    assert "camera multiplex" in (out / "results.md").read_text()
    results = (out / "results.md").read_text()
    for table in ("Table 1", "Table 2", "Table 3", "oracle camera", "joint solver"):
        assert table in results
    for figure in ("qualitative.png", "training.png", "basis.png", "rotation_errors.png"):
        assert (out / figure).stat().st_size > 0
    obj = (out / "meshes" / "ttp_kp_test0.obj").read_text().splitlines()
    # the tiny preset's template is the bird on a once-subdivided icosahedron
    assert sum(line.startswith("v ") for line in obj) == 42
    assert sum(line.startswith("f ") for line in obj) == 80
    assert (out / "runs" / "ttp_kp" / "log.csv").is_file()
    assert (out / "runs" / "ttp_kp" / "model.pt").is_file()
    assert not list(out.rglob("*.tmp*")), "a temporary file was left behind"


@pytest.mark.parametrize(
    ("script", "args", "out"),
    [
        ("reproduce_ttp.py", ["--tiny"], "out"),
        ("demo_geometry.py", [], "out"),
        ("cub_keypoints.py", ["--quick", "--synthetic"], "out"),
        ("nrsfm.py", [], "out/result.npz"),
        ("fit_camera.py", [], "out"),
    ],
)
def test_every_tool_reports_an_unwritable_out_first(tmp_path: Path, script, args, out) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args, "--out", str(blocker / out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert "--out" in result.stderr and "not a writable directory" in result.stderr
    assert result.stdout == ""  # reported before any work
    assert "rendering" not in result.stderr


def test_reproduce_ttp_multiplex_is_for_the_keypoint_free_rows_only(tmp_path: Path) -> None:
    """Which runs train on the multiplex's keypoints, and with keypoint terms (the module's
    own functions, imported from the script)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "reproduce_ttp", ROOT / "examples" / "reproduce_ttp.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
    for flags, expected in (([], True), (["--no-multiplex"], False)):
        args = module.parse_args(["--tiny", "--out", str(tmp_path), *flags])
        for method in module.METHODS:
            run = module.Run(method, method, 0, 4)
            uses = module.uses_multiplex(run, args)
            assert uses == (expected and method.endswith("_nokp")), (method, flags)
            keypoint_terms = module.train_config(run, args).weights.keypoints > 0
            assert keypoint_terms == (method.endswith("_kp") or uses), (method, flags)


def test_reproduce_ttp_refuses_to_resume_a_run_trained_otherwise(tmp_path: Path) -> None:
    """A run folder trained with other settings is not resumed (its checkpoint would carry on
    another run); the error names the settings, before any work."""
    out = tmp_path / "ttp"
    base = [
        sys.executable,
        str(ROOT / "examples" / "reproduce_ttp.py"),
        "--tiny",
        "--out",
        str(out),
    ]
    base += ["--methods", "ttp_kp", "--basis-sizes", "4", "--no-figures", "--jobs", "1"]
    first = subprocess.run(base, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    settings = json.loads((out / "runs" / "ttp_kp" / "settings.json").read_text())
    assert settings["train_rounds"] == 1 and settings["steps"] == 4
    again = subprocess.run([*base, "--train-rounds", "4"], capture_output=True, text=True)
    assert again.returncode != 0
    assert "was trained with other settings (train_rounds 1 -> 4)" in again.stderr
    same = subprocess.run(base, capture_output=True, text=True, timeout=300)  # resumes: done
    assert same.returncode == 0, same.stderr[-3000:]
