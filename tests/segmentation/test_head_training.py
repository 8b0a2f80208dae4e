"""Leave-one-video-out scoring of the mask head on small made-up videos."""

import numpy as np
import pytest

from segmentation.head import HeadNetConfig, load_head
from segmentation.head_training import HeadTrainConfig, Sample, leave_one_out, score_masks


def _video(name: str, seed: int) -> Sample:
    """A bright square moving over a dark frame; the coarse map covers its left half."""
    rng = np.random.default_rng(seed)
    n, h, w = 3, 48, 64
    frames = np.full((n, h, w, 3), 40, np.uint8)
    gt = np.zeros((n, h, w), bool)
    coarse = np.zeros((n, h, w), np.float16)
    for j in range(n):
        y, x = rng.integers(4, 20), rng.integers(4, 36)
        frames[j, y : y + 24, x : x + 24] = 220
        gt[j, y : y + 24, x : x + 24] = True
        coarse[j, y : y + 24, x : x + 12] = 0.9
    sem = rng.normal(size=(n, 6, 6, 8)).astype(np.float16)
    full = np.repeat(np.repeat(gt, 2, 1), 2, 2)  # ground truth at twice the working size
    return Sample(name, frames, sem, coarse, gt.astype(np.float16), full)


def test_score_masks_at_the_ground_truth_resolution():
    s = _video("a", 0)
    assert score_masks(s, s.gt > 0.5)["iou"] == pytest.approx(100.0)
    assert score_masks(s, np.zeros_like(s.gt, bool))["iou"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="ground truth"):
        score_masks(Sample("b", s.frames, s.sem, s.coarse, s.gt), s.gt > 0.5)


def test_leave_one_out_scores_every_video_with_a_head_that_did_not_see_it(tmp_path):
    videos = {n: _video(n, k) for k, n in enumerate(["a", "b", "c"])}
    cfg = HeadTrainConfig(
        steps=60, batch=4, crop=(48, 64), lr=2e-2, warmup=5, network=HeadNetConfig(6, 8, 4, (1, 2))
    )
    res = leave_one_out(cfg, [], videos, refine=False, folds=tmp_path, progress=False)
    assert set(res["sequences"]) == {"a", "b", "c"}
    assert set(res["mean"]) == {"coarse", "refined", "loo"}
    for name in videos:
        head, info = load_head(tmp_path / f"{name}.pt")
        assert name not in info["videos"] and len(info["videos"]) == 2
        for k in ("coarse", "refined", "loo"):
            assert 0.0 <= res["sequences"][name][k]["iou"] <= 100.0
    # the coarse masks cover half of each square
    assert res["mean"]["coarse"]["iou"] == pytest.approx(50.0, abs=1.0)
