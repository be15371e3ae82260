"""examples/nrsfm.py runs end to end at tiny sizes and writes the fields the issue asks for."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "nrsfm.py"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, str(SCRIPT), "--no-progress", "--threads", "1", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=ROOT)


def _main_in_process(monkeypatch, *args: str) -> object:
    """The example's ``main()`` in this process, for the errors it reports before any work
    (a subprocess costs two seconds of imports); returns the ``SystemExit`` code."""
    spec = importlib.util.spec_from_file_location("nrsfm_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--no-progress", *args])
    with pytest.raises(SystemExit) as stopped:
        module.main()
    return stopped.value.code


def _check_outputs(path: Path, frames: int, points: int, k: int) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        out = {key: data[key] for key in data.files}
    assert out["shapes"].shape == (frames, points, 3)
    assert out["shapes_camera"].shape == (frames, points, 3)
    assert out["rotations"].shape == (frames, 3, 3)
    assert out["coefficients"].shape == (frames, k)
    assert out["basis"].shape == (k, points, 3) and out["template"].shape == (points, 3)
    assert np.isfinite(out["shapes"]).all() and np.isfinite(out["shapes_camera"]).all()
    # object-frame shapes are centred; rotations are orthonormal
    assert np.abs(out["shapes"].mean(1)).max() < 1e-10
    eye = np.broadcast_to(np.eye(3), (frames, 3, 3))
    assert np.allclose(out["rotations"] @ out["rotations"].transpose(0, 2, 1), eye)
    # the camera-frame shape is the object-frame one rotated (and shifted in x, y)
    rotated = out["shapes"] @ out["rotations"].transpose(0, 2, 1)
    centred = out["shapes_camera"] - out["shapes_camera"].mean(1, keepdims=True)
    assert np.allclose(rotated, centred, atol=1e-9)
    # the model's frame: template + coefficients @ basis, seen by rotations @ frame_rotations
    assert out["frame_rotations"].shape == (frames, 3, 3)
    assert np.allclose(np.linalg.det(out["frame_rotations"]), 1.0)
    summary = json.loads(str(out["summary"]))  # the keys other people's scripts read
    assert {"sequence", "frames", "points", "k", "iterations", "seconds", "loss"} <= set(summary)
    assert summary["k"] == k and (summary["frames"], summary["points"]) == (frames, points)
    return out


def test_synthetic_default(tmp_path: Path) -> None:
    out_path = tmp_path / "synthetic.npz"
    result = _run(
        "--frames", "24", "--points", "10", "--k", "2", "--iterations", "12", "--out", str(out_path)
    )
    assert result.returncode == 0, result.stderr
    assert "e3D =" in result.stdout and "camera frame" in result.stdout
    out = _check_outputs(out_path, 24, 10, 2)
    summary = json.loads(str(out["summary"]))
    assert summary["sequence"] == "synthetic" and summary["k"] == 2
    assert 0 <= float(out["e3d"]) < 0.5  # flat depth is about 0.5 on the benchmark


def test_real_sequence_parses(tmp_path: Path, shared_data: Path) -> None:
    path = shared_data / "nrsfm" / "yoga.mat"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    import scipy.io

    mat = scipy.io.loadmat(path)
    frames, points = mat["W"].shape[0] // 2, mat["W"].shape[1]
    out_path = tmp_path / "yoga.npz"
    result = _run(str(path), "--k", "1", "--iterations", "2", "--out", str(out_path))
    assert result.returncode == 0, result.stderr
    out = _check_outputs(out_path, frames, points, 1)
    # x, y of the camera-frame shape reproduce W up to the residual (the rows 2f, 2f + 1)
    W = mat["W"].reshape(frames, 2, points).transpose(0, 2, 1)
    residual = np.sqrt(((out["shapes_camera"][..., :2] - W) ** 2).sum(-1).mean())
    assert residual < 0.2 * W.std()
    assert 0 < float(out["e3d"]) < 1.0 and f"e3D = {float(out['e3d']):.4f}" in result.stdout
    assert float(out["e3d_camera"]) > 0


def test_npz_input_and_bad_input(tmp_path: Path, monkeypatch, capsys) -> None:
    rng = np.random.default_rng(0)
    shape = rng.standard_normal((8, 3))
    frames = 10
    W = np.zeros((2 * frames, 8))
    for f in range(frames):
        q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        W[2 * f : 2 * f + 2] = (shape @ q.T)[:, :2].T
    W[3, 5] = np.nan  # a missing point
    np.savez(tmp_path / "tracks.npz", W=W)
    out_path = tmp_path / "tracks_out.npz"
    result = _run(
        str(tmp_path / "tracks.npz"), "--k", "0", "--iterations", "3", "--out", str(out_path)
    )
    assert result.returncode == 0, result.stderr
    assert "1 missing" in result.stdout and "e3D" not in result.stdout
    _check_outputs(out_path, frames, 8, 0)
    (tmp_path / "bad.txt").write_text("W")
    code = _main_in_process(monkeypatch, str(tmp_path / "bad.txt"))
    assert ".mat, .npz, .npy" in str(code)
    # corrupt or truncated inputs: one line naming the file, no traceback (a SystemExit with
    # a message; one of them through a real process, for what its stderr shows)
    (tmp_path / "garbage.npz").write_bytes(b"not a zip")
    (tmp_path / "truncated.npz").write_bytes((tmp_path / "tracks.npz").read_bytes()[:200])
    (tmp_path / "garbage.mat").write_bytes(b"MATLAB 5.0 MAT-file garbage")
    bad = _run(str(tmp_path / "garbage.npz"))
    assert bad.returncode != 0 and "garbage.npz" in bad.stderr, bad.stderr
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    for name in ("truncated.npz", "garbage.mat"):
        code = _main_in_process(monkeypatch, str(tmp_path / name))
        assert isinstance(code, str) and name in code and "\n" not in code.strip(), code
    # option errors: argparse's usage and one message, exit status 2
    arguments = [("--gif", str(tmp_path / "frames.png"), "--gif: expected a FILE.gif")]
    arguments += [
        (option, value, f"{option}: expected an int >= {least}")
        for option, value, least in (
            ("--threads", "0", 1),
            ("--frames", "1", 2),
            ("--points", "3", 4),
        )
    ]
    for option, value, message in arguments:
        assert _main_in_process(monkeypatch, str(tmp_path / "tracks.npz"), option, value) == 2
        assert message in capsys.readouterr().err


def test_out_writes_exactly_the_path_it_prints(tmp_path: Path) -> None:
    """``--out results`` used to print "wrote results" and write results.npz; the suffix is
    now added before the run, printed as written, and the write leaves no temporary file."""
    result = _run("--frames", "12", "--points", "8", "--k", "1", "--iterations", "3",
                  "--out", str(tmp_path / "results"))  # fmt: skip
    assert result.returncode == 0, result.stderr
    written = tmp_path / "results.npz"
    assert f"wrote {written}" in result.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.npz"]


def test_csv_input_chosen_k_and_per_frame_outputs(tmp_path: Path) -> None:
    """CSV tracks with an entry left out, K chosen by the fit, a point cloud per frame and
    pictures: each file is written and reads back."""
    rng = np.random.default_rng(1)
    shape, mode = rng.standard_normal((9, 3)), rng.standard_normal((9, 3))
    lines = ["frame,point,x,y"]
    for f in range(12):
        q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        points = ((shape + 0.3 * np.sin(f) * mode) @ q.T)[:, :2]
        lines += [f"{f},{p},{x!r},{y!r}" for p, (x, y) in enumerate(points.tolist())]
    del lines[5]
    (tmp_path / "tracks.csv").write_text("\n".join(lines) + "\n")
    out_path = tmp_path / "out.npz"
    result = _run(str(tmp_path / "tracks.csv"), "--iterations", "3", "--out", str(out_path),
                  "--points-dir", str(tmp_path / "clouds"), "--points-format", "obj",
                  "--png-dir", str(tmp_path / "png"), "--png-every", "6",
                  "--gif", str(tmp_path / "frames.gif"))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "1 missing" in result.stdout and "(chosen)" in result.stdout
    with np.load(out_path) as data:
        k = int(json.loads(str(data["summary"]))["k"])
    assert 1 <= k <= 15
    _check_outputs(out_path, 12, 9, k)
    clouds = sorted((tmp_path / "clouds").iterdir())
    assert [p.name for p in clouds[:2]] == ["frame_0000.obj", "frame_0001.obj"]
    assert len(clouds) == 12 and clouds[0].read_text().count("\nv ") == 8
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [
        "frame_0000.png",
        "frame_0006.png",
    ]
    from PIL import Image

    with Image.open(tmp_path / "frames.gif") as gif:  # the same two frames, animated
        assert gif.format == "GIF" and gif.n_frames == 2
    assert not list(tmp_path.glob(".*.tmp"))
