"""The committed classifier weights: they load, fit the budget and classify synthetic validation clips."""

import numpy as np
import pytest

from recon.synthetic import make_clip
from segmentation.backbone import load_lite0
from segmentation.features import WindowFeatures
from segmentation.masks import (
    DEFAULT_WEIGHTS,
    classify_windows,
    coarse_probabilities,
    load_classifier,
    window_spacing,
)
from segmentation.metrics import sequence_metrics
from segmentation.network import count_parameters
from segmentation.synthdata import SynthDataConfig, make_training_window
from segmentation.training import _ap
from stillsplat.config import _build


def test_committed_weights_load_and_fit_the_budget():
    assert DEFAULT_WEIGHTS.is_file(), f"{DEFAULT_WEIGHTS} is missing: run apps/train_segmenter.py"
    assert DEFAULT_WEIGHTS.stat().st_size <= 15e6
    model, feat_cfg, info = load_classifier()
    assert count_parameters(model) <= 3e6
    assert "validation_pixels" in info and "train_config" in info


@pytest.mark.slow
def test_committed_weights_classify_synthetic_validation_clips():
    """Held-out synthetic clips (validation seeds, never trained on): the dynamic tracks rank
    well above the static ones, and the coarse masks overlap the moving objects.

    Measured with the committed weights on these four clips: see segmentation/weights/segmenter.json
    for the 20-clip validation figures (track AP 0.83, refined pixel IoU 54)."""
    model, feat_cfg, info = load_classifier()
    train_cfg = info["train_config"]
    data_cfg = _build(SynthDataConfig, train_cfg["data"])
    backbone = load_lite0()
    val_seed = int(train_cfg["val_seed"])
    aps, ious, shares = [], [], []
    for seed in range(val_seed, val_seed + 4):  # the first validation clips, never seen in training
        w = make_training_window(seed, data_cfg, feat_cfg, backbone)
        wf = WindowFeatures(w.frames, w.ref, np.arange(len(w.label)), w.xy, w.visible, w.traj, w.sem)
        probs = classify_windows(model, [wf])
        aps.append(_ap(np.asarray(probs[0]), w.label.astype(bool)))
        shares.append(float(w.label.mean()))
        clip = make_clip(seed, **{**data_cfg.synthetic, "num_frames": int(w.info["num_frames"])})
        n, h, wd = clip.video.gt_masks.shape
        coarse = coarse_probabilities([wf], probs, n, h, wd, sigma=0.7 * window_spacing([wf]))[w.frames] > 0.7
        ious.append(sequence_metrics(coarse, clip.video.gt_masks[w.frames])["iou"])
    # chance AP is the dynamic share of the tracks (about 0.15 to 0.3 here)
    assert np.nanmean(aps) >= 0.6 and np.nanmean(aps) >= 2 * np.mean(shares), (aps, shares)
    assert np.mean(ious) >= 30, ious
