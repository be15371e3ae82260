"""The NR-SfM figures of docs/nrsfm.rst: ``ttp.nrsfm.fit`` with its defaults on the Akhter et al.
sequences, against K, with entries missing and with noise.

Every run is ``fit(points2d, k, visibility)`` with no other option; one JSON line per run is
appended to ``OUT/runs_PART.jsonl`` (a run already there is skipped, so an interrupted study
resumes), and ``--figure`` draws e3D against K from it.

Run (each part on its own, from the repository root):
    python scripts/nrsfm_study.py --part bmm --out results/nrsfm_study
    python scripts/nrsfm_study.py --part auto --out results/nrsfm_study
    python scripts/nrsfm_study.py --part k --out results/nrsfm_study
    python scripts/nrsfm_study.py --part missing --out results/nrsfm_study
    python scripts/nrsfm_study.py --part frames --out results/nrsfm_study
    python scripts/nrsfm_study.py --figure --out results/nrsfm_study
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from ttp.data import load_tracks
from ttp.geometry import geodesic_distance, nearest_rotation
from ttp.metrics import nrsfm_error
from ttp.models import atomic_save_figure, atomic_write_text
from ttp.nrsfm import fit, rigid_factorization, robust_object_frame

SEQUENCES = ("drink", "pickup", "yoga", "stretch", "dance")
#: the basis sizes of the original authors (BMM)
AUTHORS_K = {"drink": 12, "pickup": 12, "yoga": 10, "stretch": 11, "dance": 10}
#: dance's camera is fixed, so its ground truth is in the camera frame (docs/nrsfm.rst)
CAMERA_FRAME = {"dance"}
K_VALUES = (2, 4, 6, 8, 10, 12, 15)


def corrupt(points2d: np.ndarray, kind: str, level: float, seed: int) -> np.ndarray:
    """Tracks with entries removed (NaN) at random or in bursts, or with Gaussian noise of
    ``level`` times the shapes' RMS extent."""
    g = np.random.default_rng(seed)
    out = points2d.copy()
    frames, n = out.shape[:2]
    if kind == "random":
        out[g.random((frames, n)) < level] = np.nan
    elif kind == "bursts":  # per point, occlusions of F/10 frames until `level` of it is gone
        length = max(1, frames // 10)
        for p in range(n):
            gone = np.zeros(frames, bool)
            while gone.mean() < level:
                start = g.integers(0, frames - length + 1)
                gone[start : start + length] = True
            out[gone, p] = np.nan
    elif kind == "noise":
        centred = points2d - points2d.mean(1, keepdims=True)
        extent = np.sqrt((centred**2).sum(-1).mean())
        out = out + level * extent * g.standard_normal(out.shape)
    return out


def run(name: str, k: int | None, kind: str, level: float, root: Path) -> dict:
    tracks = load_tracks(root / f"{name}.mat")
    points2d = corrupt(tracks.points2d(), kind, level, seed=0) if kind != "none" else None
    u = torch.as_tensor(tracks.points2d() if points2d is None else points2d)
    start = time.perf_counter()
    result = fit(u, k)
    seconds = time.perf_counter() - start
    shapes = result.shapes_camera if name in CAMERA_FRAME else result.shapes
    e3d = float(nrsfm_error(shapes, torch.as_tensor(tracks.shapes())))
    return {
        "sequence": name,
        "k": k,
        "chosen_k": result.num_modes,
        "rank": result.rank,
        "kind": kind,
        "level": level,
        "e3d": e3d,
        "seconds": round(seconds, 2),
        "threads": torch.get_num_threads(),
    }


def aligned_to_mean(shapes: torch.Tensor, rounds: int = 30) -> torch.Tensor:
    """(F, P, 3) every frame rotated onto the frames' mean shape by least squares (iterated
    generalised Procrustes, rotations only), centroids removed: the least-squares object
    frame, against ``ttp.nrsfm.robust_object_frame``'s."""
    centred = shapes - shapes.mean(1, keepdim=True)
    aligned, mean = centred, centred[0]
    for _ in range(rounds):
        rotation = nearest_rotation(mean.mT @ centred)  # (F, 3, 3): R x_fp ~ mean_p
        aligned = centred @ rotation.mT
        mean = aligned.mean(0)
    return aligned


def frames_run(name: str, root: Path) -> dict:
    """The default fit (authors' K) in its object frame (the robust one), in the least-squares
    object frame and in the frame of the step-1 factorisation's cameras (its camera-frame
    shapes rotated by them: BMM's and PTA's frame); and the ground truth rotated per frame
    into the two object frames, scored against itself (each frame's floor)."""
    tracks = load_tracks(root / f"{name}.mat")
    u = torch.as_tensor(tracks.points2d())
    truth = torch.as_tensor(tracks.shapes())
    result = fit(u, AUTHORS_K[name])
    cameras = rigid_factorization(
        u, rank=result.rank, generator=torch.Generator().manual_seed(0)
    ).rotation
    # the refined model's cameras and the step-1 ones differ by one rotation Q of the whole
    # sequence (refined ~ R_fact Q) besides the per-frame differences: remove it first
    refined = result.rotation @ result.frame_rotation
    common = nearest_rotation((cameras.mT @ refined).sum(0))
    return {
        "sequence": name,
        "k": AUTHORS_K[name],
        "kind": "frames",
        "level": 0.0,
        "e3d": float(nrsfm_error(result.shapes, truth)),
        "e3d_least_squares_frame": float(nrsfm_error(aligned_to_mean(result.shapes), truth)),
        "e3d_factorization_frame": float(nrsfm_error(result.shapes_camera @ cameras, truth)),
        "e3d_truth_least_squares_frame": float(nrsfm_error(aligned_to_mean(truth), truth)),
        "e3d_truth_robust_frame": float(nrsfm_error(robust_object_frame(truth).shapes, truth)),
        "camera_difference_median_deg": float(
            geodesic_distance(refined, cameras @ common).rad2deg().median()
        ),
    }


def jobs(part: str) -> list[tuple[str, int | None, str, float]]:
    if part == "frames":
        return [(s, AUTHORS_K[s], "frames", 0.0) for s in SEQUENCES]
    if part == "bmm":
        return [(s, AUTHORS_K[s], "none", 0.0) for s in SEQUENCES]
    if part == "auto":
        return [(s, None, "none", 0.0) for s in SEQUENCES]
    if part == "k":
        return [(s, k, "none", 0.0) for s in SEQUENCES for k in K_VALUES]
    levels = [("random", 0.1), ("random", 0.3), ("random", 0.5), ("bursts", 0.1)]
    levels += [("bursts", 0.3), ("bursts", 0.5), ("noise", 0.01), ("noise", 0.05)]
    return [(s, AUTHORS_K[s], kind, level) for s in SEQUENCES for kind, level in levels]


def figure(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for name in SEQUENCES:
        rows = sorted(
            (r["k"], r["e3d"])
            for r in records
            if r["sequence"] == name and r["kind"] == "none" and r["k"] is not None
        )
        if rows:
            ax.plot(*zip(*rows, strict=True), marker="o", label=name)
    ax.set_xlabel("K (modes)")
    ax.set_ylabel("e3D")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("ttp.nrsfm.fit, defaults, against K")
    fig.tight_layout()
    atomic_save_figure(fig, path)


def table(records: list[dict]) -> str:
    """The reST list-table of the missing-data and noise runs, each with its ratio to the
    complete tracks' e3D (the ``bmm`` part's run of the same sequence)."""
    complete = {
        r["sequence"]: r["e3d"]
        for r in records
        if r["kind"] == "none" and r["k"] == AUTHORS_K[r["sequence"]]
    }
    order = {"random": 0, "bursts": 1, "noise": 2}
    columns = sorted({(r["kind"], r["level"]) for r in records if r["kind"] in order})
    columns.sort(key=lambda c: (order[c[0]], c[1]))
    heads = {"random": "random", "bursts": "bursts", "noise": "noise"}
    lines = [".. list-table::", "   :header-rows: 1", "", "   * - sequence", "     - complete"]
    lines += [f"     - {heads[k]} {level:g}" for k, level in columns]
    for name in SEQUENCES:
        if name not in complete:
            continue
        lines += [f"   * - {name}", f"     - {complete[name]:.4f}"]
        for kind, level in columns:
            found = [
                r for r in records if (r["sequence"], r["kind"], r["level"]) == (name, kind, level)
            ]
            cell = (
                f"{found[0]['e3d']:.4f} ({found[0]['e3d'] / complete[name]:.2f}x)"
                if found
                else "n/m"
            )
            lines.append(f"     - {cell}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=("bmm", "auto", "k", "missing", "frames"))
    parser.add_argument("--sequences", nargs="+", choices=SEQUENCES, default=SEQUENCES)
    parser.add_argument("--figure", action="store_true", help="draw e3D against K")
    parser.add_argument("--table", action="store_true", help="print the missing-data table")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    root = Path(os.environ.get("TTP_SHARED_DATA", "../shared/data")) / "nrsfm"
    args.out.mkdir(parents=True, exist_ok=True)
    records = [
        json.loads(line)
        for path in sorted(args.out.glob("runs_*.jsonl"))
        for line in path.read_text().splitlines()
    ]
    if args.part:
        log = args.out / f"runs_{args.part}.jsonl"  # one file per part: parts may run at once
        done = {(r["sequence"], r["k"], r["kind"], r["level"]) for r in records}
        lines = log.read_text().splitlines() if log.exists() else []
        records = [json.loads(line) for line in lines]
        for job in jobs(args.part):
            if job in done or job[0] not in args.sequences:
                continue
            record = frames_run(job[0], root) if job[2] == "frames" else run(*job, root)
            print(json.dumps(record), flush=True)
            records.append(record)
            text = "".join(json.dumps(r) + "\n" for r in records)
            atomic_write_text(text, log)
    if args.figure:
        figure(records, args.out / "e3d_against_k.png")
    if args.table:
        print(table(records))


if __name__ == "__main__":
    main()
