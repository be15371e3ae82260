"""Tests for ``ttp.metrics.keypoints``: CMR / TTP keypoint PCK and CSM keypoint-transfer PCK.

References: numpy transcriptions of CMR's ``benchmark/evaluate.py`` (per-keypoint fraction of
visible instances with error below the threshold, then the mean over keypoints) and of the
"instance average" of CSM's ``benchmark/cub/pck_eval.py`` (the fraction over every transferred
keypoint), brute-force loops, and hand-counted cases.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttp.geometry import ShapeError
from ttp.metrics import keypoint_pck, keypoint_pck_per_keypoint, transfer_pck

F64 = torch.float64


def problem(batch=40, n=15, *, dtype=F64, seed=0, visible=0.8):
    """Keypoints in pixels with bbox-sized errors; some keypoints never visible."""
    g = torch.Generator().manual_seed(seed)
    target = 300.0 * torch.rand(batch, n, 2, generator=g, dtype=F64)
    bbox = 100.0 + 200.0 * torch.rand(batch, generator=g, dtype=F64)
    points = target + 0.12 * bbox[:, None, None] * torch.randn(batch, n, 2, generator=g, dtype=F64)
    visibility = torch.rand(batch, n, generator=g, dtype=F64) < visible
    visibility[:, -1] = False  # a keypoint never visible
    return points.to(dtype), target.to(dtype), visibility, bbox.to(dtype)


def cmr_pck(points, target, visibility, normalizer, thresholds):
    """CMR's evaluate(): kps_err normalised, per-keypoint correct / visible, mean over keypoints
    (restricted to keypoints seen at least once, where CMR would divide by zero)."""
    err = np.linalg.norm(points.double().numpy() - target.double().numpy(), axis=2)
    err = err / normalizer.double().numpy()[:, None]
    vis = visibility.double().numpy()
    n_vis = vis.sum(axis=0)
    seen = n_vis > 0
    return [((((err < t) * vis).sum(axis=0))[seen] / n_vis[seen]).mean() for t in thresholds]


def csm_instance_pck(points, target, visibility, image_size, thresholds):
    """CSM's instance average: the errors of all commonly visible keypoints, pooled."""
    err = np.linalg.norm(points.double().numpy() - target.double().numpy(), axis=2) / image_size
    samples = err[visibility.numpy().astype(bool)]
    return [np.mean(samples < t) for t in thresholds]


# ----------------------------------------------------------------------------------------------
# keypoint_pck (CMR / TTP)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("thresholds", [(0.1, 0.15), (0.05,), (0.1, 0.2, 0.3)])
def test_keypoint_pck_matches_cmr(dtype, thresholds):
    points, target, visibility, bbox = problem(dtype=dtype)
    pck = keypoint_pck(points, target, visibility, bbox, thresholds)
    assert pck.shape == (len(thresholds),) and pck.dtype == dtype
    expected = cmr_pck(points, target, visibility, bbox, thresholds)
    np.testing.assert_allclose(pck.double().numpy(), expected, rtol=1e-6 if dtype != F64 else 1e-12)
    assert 0.0 < float(pck[0]) < 1.0


def test_per_keypoint_matches_loops():
    points, target, visibility, bbox = problem(batch=12, n=5, seed=1)
    per = keypoint_pck_per_keypoint(points, target, visibility, bbox, (0.1, 0.15))
    assert per.shape == (2, 5)
    for t, alpha in enumerate((0.1, 0.15)):
        for n in range(5):
            hits = [
                float(torch.linalg.norm(points[b, n] - target[b, n]) / bbox[b] < alpha)
                for b in range(12)
                if visibility[b, n]
            ]
            assert float(per[t, n]) == pytest.approx(np.mean(hits) if hits else 0.0)
    seen = visibility.sum(0) > 0
    torch.testing.assert_close(
        keypoint_pck(points, target, visibility, bbox), per[:, seen].mean(dim=1)
    )


def test_macro_average_over_keypoints_not_instances():
    """Keypoint 0 visible 3 times (all correct), keypoint 1 once (wrong): (1 + 0) / 2."""
    target = torch.zeros(3, 2, 2)
    points = torch.zeros(3, 2, 2)
    points[0, 1] = torch.tensor([1.0, 0.0])
    visibility = torch.tensor([[True, True], [True, False], [True, False]])
    pck = keypoint_pck(points, target, visibility, torch.ones(3), thresholds=(0.1,))
    assert pck.tolist() == [0.5]


def test_threshold_is_strict_and_normalised():
    target = torch.zeros(1, 1, 2, dtype=F64)
    points = torch.tensor([[[3.0, 4.0]]], dtype=F64)  # error 5
    visibility = torch.ones(1, 1, dtype=F64)
    assert keypoint_pck(points, target, visibility, torch.tensor([50.0], dtype=F64)).tolist() == [
        0.0,
        1.0,
    ]  # 5 / 50 = 0.1 is not < 0.1


def test_float_visibility_equals_bool():
    points, target, visibility, bbox = problem(seed=2)
    torch.testing.assert_close(
        keypoint_pck(points, target, visibility, bbox),
        keypoint_pck(points, target, visibility.to(F64), bbox),
    )


def test_invisible_entries_do_not_matter():
    points, target, visibility, bbox = problem(seed=3)
    noisy = torch.where(visibility[..., None], points, torch.full_like(points, 1e9))
    torch.testing.assert_close(
        keypoint_pck(noisy, target, visibility, bbox),
        keypoint_pck(points, target, visibility, bbox),
    )


def test_no_visible_keypoint_raises():
    points, target, _, bbox = problem(batch=3, n=4)
    visibility = torch.zeros(3, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="visibility: no keypoint is visible in any instance"):
        keypoint_pck(points, target, visibility, bbox)
    per = keypoint_pck_per_keypoint(points, target, visibility, bbox)
    assert (per == 0).all() and per.shape == (2, 4)


def test_keypoint_pck_errors():
    points, target, visibility, bbox = problem(batch=3, n=4)
    with pytest.raises(ShapeError, match=r"points: expected shape \(B, N, 2\), got \(3, 4\)"):
        keypoint_pck(points[..., 0], target, visibility, bbox)
    with pytest.raises(ShapeError, match=r"target: expected shape \(B, N, 2\) with B=3, N=4"):
        keypoint_pck(points, target[:, :3], visibility, bbox)
    with pytest.raises(ShapeError, match=r"visibility: expected shape \(B, N\) with B=3, N=4"):
        keypoint_pck(points, target, visibility[:, :2], bbox)
    with pytest.raises(TypeError, match="visibility: expected a bool or floating-point tensor"):
        keypoint_pck(points, target, visibility.long(), bbox)
    with pytest.raises(TypeError, match=r"visibility: expected a torch\.Tensor, got list"):
        keypoint_pck(points, target, [[True]], bbox)
    with pytest.raises(ShapeError, match=r"normalizer: expected shape \(B,\) with B=3"):
        keypoint_pck(points, target, visibility, bbox[:2])
    with pytest.raises(TypeError, match=r"normalizer: expected a floating-point tensor"):
        keypoint_pck(points, target, visibility, bbox.long())
    # a negative normaliser made every keypoint correct (PCK 1.0); zero and NaN divide
    for bad, message in ((-bbox, "positive"), (0 * bbox, "positive"), (bbox * torch.nan, "finite")):
        with pytest.raises(ValueError, match=f"normalizer: expected {message}"):
            keypoint_pck(points, target, visibility, bad)
    with pytest.raises(TypeError, match=r"target: expected a floating-point tensor"):
        keypoint_pck(points, target.long(), visibility, bbox)
    with pytest.raises(ValueError, match="thresholds: expected at least one threshold"):
        keypoint_pck(points, target, visibility, bbox, thresholds=())
    with pytest.raises(TypeError, match="thresholds: expected a sequence of floats, got float"):
        keypoint_pck(points, target, visibility, bbox, thresholds=0.1)


def test_device_preserved(device):
    points, target, visibility, bbox = problem()
    pck = keypoint_pck(points.to(device), target.to(device), visibility.to(device), bbox.to(device))
    assert pck.device == points.to(device).device


# ----------------------------------------------------------------------------------------------
# transfer_pck (CSM)
# ----------------------------------------------------------------------------------------------


def test_transfer_pck_matches_csm_instance_average(dtype):
    points, target, visibility, _ = problem(dtype=dtype, seed=4)
    pck = transfer_pck(points, target, visibility, 256.0)
    assert pck.shape == (3,) and pck.dtype == dtype
    expected = csm_instance_pck(points, target, visibility, 256.0, (0.05, 0.1, 0.2))
    np.testing.assert_allclose(pck.double().numpy(), expected, rtol=1e-6 if dtype != F64 else 1e-12)


def test_transfer_pck_is_a_micro_average():
    """Keypoint 0 visible 3 times (all correct), keypoint 1 once (wrong): 3 / 4, not 1 / 2."""
    target = torch.zeros(3, 2, 2)
    points = torch.zeros(3, 2, 2)
    points[0, 1] = torch.tensor([100.0, 0.0])
    visibility = torch.tensor([[True, True], [True, False], [True, False]])
    assert transfer_pck(points, target, visibility, 256.0, (0.1,)).tolist() == [0.75]
    pck = keypoint_pck(points, target, visibility, torch.full((3,), 256.0), (0.1,))
    assert pck.tolist() == [0.5]  # the two protocols differ


def test_transfer_pck_image_size_forms():
    points, target, visibility, _ = problem(seed=5)
    reference = transfer_pck(points, target, visibility, 256.0)
    torch.testing.assert_close(
        transfer_pck(points, target, visibility, torch.tensor(256.0, dtype=F64)), reference
    )
    torch.testing.assert_close(
        transfer_pck(points, target, visibility, torch.full((40,), 256.0, dtype=F64)), reference
    )


def test_transfer_pck_errors():
    points, target, visibility, _ = problem(batch=3, n=4)
    with pytest.raises(ValueError, match="visibility: no keypoint is visible in both images"):
        transfer_pck(points, target, torch.zeros(3, 4), 256.0)
    with pytest.raises(TypeError, match="image_size: expected a float or a tensor, got str"):
        transfer_pck(points, target, visibility, "256")
    with pytest.raises(ShapeError, match=r"image_size: expected shape \(B,\) with B=3, got \(2,\)"):
        transfer_pck(points, target, visibility, torch.ones(2, dtype=F64))
    with pytest.raises(TypeError, match=r"image_size: expected a floating-point tensor"):
        transfer_pck(points, target, visibility, torch.ones(3, dtype=torch.int64))
