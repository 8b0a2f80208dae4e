"""The committed classifier weights: they load, fit the budget, agree with their configuration
and summary, and classify synthetic validation clips."""

import subprocess
from pathlib import Path

import numpy as np
import pytest

from common.config import build_config
from recon.synthetic import make_clip
from segmentation.backbone import load_lite0
from segmentation.features import FeatureConfig, WindowFeatures
from segmentation.masks import (
    DEFAULT_WEIGHTS,
    SegmentationConfig,
    classify_windows,
    coarse_masks,
    load_classifier,
)
from segmentation.metrics import sequence_metrics
from segmentation.network import NetworkConfig, count_parameters
from segmentation.synthdata import SynthDataConfig, make_training_window
from segmentation.training import SegmenterTrainConfig, _ap

REPO = Path(__file__).resolve().parents[2]


def test_committed_weights_load_and_fit_the_budget():
    assert DEFAULT_WEIGHTS.is_file(), f"{DEFAULT_WEIGHTS} is missing: run apps/train_segmenter.py"
    assert DEFAULT_WEIGHTS.stat().st_size <= 15e6
    model, feat_cfg, info = load_classifier()
    assert count_parameters(model) <= 3e6
    assert "validation_pixels" in info and "train_config" in info


def test_the_shipped_weights_configuration_and_summary_agree():
    """segmenter.pt, segmenter.yaml (its training configuration) and segmenter.json (its
    summary) describe the same training, and record what trained it."""
    import json

    import torch
    import yaml

    payload = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    summary = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    config = yaml.safe_load(DEFAULT_WEIGHTS.with_suffix(".yaml").read_text())
    from_yaml = build_config(SegmenterTrainConfig, config)
    from_pt = build_config(SegmenterTrainConfig, payload["info"]["train_config"])
    assert from_yaml == from_pt
    assert build_config(NetworkConfig, payload["network"]) == from_yaml.network
    assert build_config(FeatureConfig, payload["features"]) == from_yaml.features
    for key in ("validation_tracks", "validation_pixels", "trained_with"):
        assert payload["info"][key] == summary[key], key
    assert summary["train_windows"] == from_yaml.train_clips
    assert summary["val_windows"] == from_yaml.val_clips
    trained = summary["trained_with"]
    assert len(trained["commit"]) == 40
    git = REPO / ".git"
    if git.exists():  # a checkout: the commit is in its history
        found = subprocess.run(["git", "cat-file", "-e", trained["commit"]], cwd=REPO)
        assert found.returncode == 0, trained["commit"]
    if trained["versions"] is None:  # weights older than the recording: it says so
        assert "not recorded" in trained["source"]
    else:
        assert trained["dirty"] is False
        assert all(trained["versions"][k] for k in ("python", "torch", "numpy"))


@pytest.mark.slow
def test_committed_weights_classify_synthetic_validation_clips():
    """Held-out synthetic clips (validation seeds, never trained on): the dynamic tracks rank
    well above the static ones, and the coarse masks overlap the moving objects.

    Measured with the committed weights on these four clips: see segmentation/weights/segmenter.json
    for the 20-clip validation figures (track AP 0.83, refined pixel IoU 56)."""
    model, feat_cfg, info = load_classifier()
    train_cfg = info["train_config"]
    data_cfg = build_config(SynthDataConfig, train_cfg["data"])
    backbone = load_lite0()
    val_seed = int(train_cfg["val_seed"])
    seg = SegmentationConfig()  # the pipeline's splat and threshold
    aps, ious, shares = [], [], []
    for seed in range(val_seed, val_seed + 4):  # the first validation clips, never seen in training
        w = make_training_window(seed, data_cfg, feat_cfg, backbone)
        wf = WindowFeatures(
            w.frames, w.ref, np.arange(len(w.label)), w.xy, w.visible, w.traj, w.sem
        )
        probs = classify_windows(model, [wf])
        aps.append(_ap(np.asarray(probs[0]), w.label.astype(bool)))
        shares.append(float(w.label.mean()))
        clip = make_clip(seed, **{**data_cfg.synthetic, "num_frames": int(w.info["num_frames"])})
        coarse = coarse_masks([wf], probs, clip.video.frames, seg)[w.frames] > seg.threshold
        ious.append(sequence_metrics(coarse, clip.video.gt_masks[w.frames])["iou"])
    # chance AP is the dynamic share of the tracks (about 0.15 to 0.3 here)
    assert np.nanmean(aps) >= 0.6 and np.nanmean(aps) >= 2 * np.mean(shares), (aps, shares)
    assert np.mean(ious) >= 30, ious


@pytest.mark.slow
def test_committed_weights_segment_a_synthetic_validation_clip():
    """One held-out clip end to end through the mask stage: computed tracks and depth, the
    generator's cameras, the committed weights, coarse masks and Algorithm 1 with defaults.

    The clip is fixed by its settings, not picked by its result: the first validation seed, a
    sideways-moving camera and one moving object of 30-50% of the frame height (17% of the pixels).
    Measured: coarse IoU 70.8, refined IoU 90.9 (precision 92.0, recall 98.6)."""
    from recon.depth import estimate_depth
    from recon.tracks import compute_tracks
    from segmentation.masks import segment_video

    _, _, info = load_classifier()
    seed = int(info["train_config"]["val_seed"])
    clip = make_clip(
        seed, num_frames=20, camera_motion="sideways", num_objects=1, object_size_range=(0.3, 0.5)
    )
    flows: dict = {}
    tracks = compute_tracks(clip.video.frames, flows=flows)
    depth = estimate_depth(clip.video.frames, clip.cameras, flows=flows)
    masks = segment_video(clip.video, tracks, clip.cameras, depth, SegmentationConfig())
    gt = clip.video.gt_masks
    assert 0.05 < gt.mean() < 0.5  # a moving object that neither vanishes nor fills the frame
    refined = sequence_metrics(masks.final, gt)
    assert refined["iou"] >= 70, refined
    assert sequence_metrics(masks.coarse > 0.7, gt)["iou"] >= 50
