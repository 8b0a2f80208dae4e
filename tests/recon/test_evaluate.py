"""Track and depth error figures."""

from __future__ import annotations

import numpy as np
import pytest

from recon.evaluate import depth_abs_rel, query_points, track_epe, track_metrics
from recon.types import Tracks


def _tracks(xy: np.ndarray, visible: np.ndarray | None = None) -> Tracks:
    return Tracks(
        xy.astype(np.float32), np.ones(xy.shape[:2], bool) if visible is None else visible
    )


def test_track_epe():
    rng = np.random.default_rng(0)
    gt = _tracks(rng.random((5, 7, 2)) * 100)
    assert track_epe(gt, gt) == 0.0
    shifted = _tracks(gt.xy + np.array([3.0, 4.0]))
    assert np.isclose(track_epe(shifted, gt), 5.0)
    # only selected tracks and pairs visible in both count
    pred = _tracks(gt.xy.copy())
    pred.xy[:, 0] += 100.0
    mask = np.ones(7, bool)
    mask[0] = False
    assert track_epe(pred, gt, mask) == 0.0
    hidden = pred.visible.copy()
    hidden[:, 0] = False
    assert track_epe(_tracks(pred.xy, hidden), gt) == 0.0
    assert np.isnan(track_epe(_tracks(gt.xy, np.zeros((5, 7), bool)), gt))
    with pytest.raises(ValueError, match="same"):
        track_epe(_tracks(gt.xy[:, :3]), gt)
    with pytest.raises(ValueError, match="mask"):
        track_epe(gt, gt, np.ones(3, bool))


def test_track_metrics_counts_coverage():
    gt = _tracks(np.zeros((4, 10, 2)))
    vis = np.ones((4, 10), bool)
    vis[2:, :5] = False  # half the tracks lost after frame 1
    m = track_metrics(_tracks(np.zeros((4, 10, 2)), vis), gt)
    # frame 0 is every track's query frame and is not scored: 20 of 30 pairs are covered
    assert m["coverage"] == pytest.approx(20 / 30) and m["epe_median"] == 0.0
    assert m["within_1px"] == 1.0 and m["visible_precision"] == 1.0 and m["pairs"] == 20


def test_query_frame_is_not_scored():
    gt = _tracks(np.zeros((3, 4, 2)))
    pred = _tracks(np.zeros((3, 4, 2)))
    pred.xy[1:] += 2.0  # exact at the query frame only, then 2 * sqrt(2) off
    assert track_epe(pred, gt) == pytest.approx(2 * np.sqrt(2))


def test_query_points():
    xy = np.arange(3 * 2 * 2, dtype=np.float32).reshape(3, 2, 2)
    vis = np.array([[False, True], [True, True], [True, False]])
    q = query_points(Tracks(xy, vis))
    assert q.shape == (2, 3)
    assert np.allclose(q[0], [1, *xy[1, 0]]) and np.allclose(q[1], [0, *xy[0, 1]])


def test_depth_abs_rel_is_scale_free():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1, 10, (2, 8, 8))
    assert depth_abs_rel(gt * 3.7, gt) == pytest.approx(0.0, abs=1e-12)
    noisy = gt * np.where(rng.random(gt.shape) < 0.5, 1.1, 0.9)
    assert depth_abs_rel(noisy, gt) == pytest.approx(0.1, abs=0.02)
    pred = gt.copy()
    pred[0, 0, 0] = 0.0  # unknown pixels are left out
    pred[0, 0, 1] = 1e3
    valid = np.ones(gt.shape, bool)
    valid[0, 0, 1] = False
    assert depth_abs_rel(pred, gt, valid) == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(depth_abs_rel(np.zeros_like(gt), gt))
    with pytest.raises(ValueError, match="shape"):
        depth_abs_rel(gt[:1], gt)
    with pytest.raises(ValueError, match="valid"):
        depth_abs_rel(gt, gt, valid[:1])
