import numpy as np
import pytest
import skimage.data

from segmentation.baseline import (
    BaselineConfig,
    baseline_masks,
    homography_residual,
    residual_maps,
)
from segmentation.metrics import sequence_metrics


def _panning_clip(n: int = 4):
    """A photo panning right by 2 px per frame with a textured square moving down by 4 px per
    frame."""
    bg = skimage.data.astronaut()  # 512 x 512
    patch = skimage.data.coffee()[100:160, 200:260]
    frames, masks = [], []
    for t in range(n):
        f = bg[100:220, 50 + 2 * t : 50 + 2 * t + 200].copy()
        m = np.zeros(f.shape[:2], bool)
        y, x = 20 + 4 * t, 70
        f[y : y + 50, x : x + 50] = patch[:50, :50]
        m[y : y + 50, x : x + 50] = True
        frames.append(f)
        masks.append(m)
    return np.stack(frames), np.stack(masks)


def test_baseline_finds_the_independently_moving_square():
    frames, gt = _panning_clip()
    pred = baseline_masks(frames, BaselineConfig(width=200), progress=False)
    assert pred.shape == gt.shape and pred.dtype == bool
    m = sequence_metrics(pred, gt)
    assert m["iou"] > 50, m
    assert m["acc"] > 90, m


def test_residual_maps_are_large_on_the_mover_only():
    frames, gt = _panning_clip()
    res = np.stack(list(residual_maps(frames, BaselineConfig(width=200))))
    assert res.shape == gt.shape and res.dtype == np.float32
    inner = np.zeros_like(gt)
    inner[:, 5:-5, 5:-5] = True  # away from the frame's border, where the flow is unreliable
    assert np.median(res[gt]) > 2.0 > 0.5 > np.median(res[~gt & inner])
    # half the working width: residuals in the pixels of that size
    half = np.stack(list(residual_maps(frames, BaselineConfig(width=100))))
    assert half.shape == (4, 60, 100)
    assert np.median(half[:, 10:35, 35:60]) == pytest.approx(np.median(res[gt]) / 2, rel=0.35)
    # one frame: no neighbour, no residual
    assert not np.any(next(residual_maps(frames[:1])))


def test_homography_residual_is_zero_for_a_pure_homography():
    h, w = 40, 60
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    flow = np.stack([0.02 * xs + 1.0, -0.01 * ys + 0.5], -1)  # an affine motion
    res = homography_residual(flow)
    assert res.shape == (h, w)
    assert float(res.max()) < 1e-2


def test_baseline_rejects_bad_input():
    with pytest.raises(ValueError, match="uint8"):
        baseline_masks(np.zeros((2, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="2 frames"):
        baseline_masks(np.zeros((1, 8, 8, 3), np.uint8))
