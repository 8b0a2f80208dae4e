"""The mask head: shapes, weights files, the masks stage's use of it, and its training."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from segmentation.head import (
    DEFAULT_HEAD_WEIGHTS,
    HeadConfig,
    HeadNetConfig,
    MaskHead,
    flow_cue_maps,
    load_head,
    predict_masks,
    save_head,
    supported_regions,
)
from segmentation.head_training import HeadTrainConfig, Sample, head_loss, train_head
from segmentation.masks import CoarseEvidence, SegmentationConfig, final_masks

SMALL = HeadNetConfig(sem_channels=6, dim=8, fine=4, dilations=(1, 2))


def _inputs(n=2, h=40, w=56, c=6, seed=0):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8)
    sem = rng.normal(size=(n, c, -(-h // 8), -(-w // 8))).astype(np.float32)
    coarse = rng.random((n, h, w)).astype(np.float32)
    return frames, sem, coarse


def test_head_gives_a_probability_per_pixel():
    torch.manual_seed(0)
    head = MaskHead(SMALL).eval()
    frames, sem, coarse = _inputs(h=41, w=57)  # sizes that are not multiples of the strides
    sem = np.random.default_rng(1).normal(size=(2, 6, 6, 8)).astype(np.float32)
    prob = predict_masks(head, frames, sem, coarse, batch=1)
    assert prob.shape == (2, 41, 57) and prob.dtype == np.float32
    assert np.all((prob >= 0) & (prob <= 1))
    with pytest.raises(ValueError, match="disagree"):
        predict_masks(head, frames[:1], sem, coarse)
    with pytest.raises(ValueError, match="channels"):
        predict_masks(head, frames, sem[:, :5], coarse)


def test_head_weights_round_trip_and_errors(tmp_path):
    torch.manual_seed(0)
    head = MaskHead(SMALL).eval()
    save_head(tmp_path / "h.pt", head, {"note": "x"})
    loaded, info = load_head(tmp_path / "h.pt")
    assert info == {"note": "x"} and loaded.cfg == SMALL
    for (k, a), b in zip(head.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a.half().float(), b), k  # stored as float16
    with pytest.raises(FileNotFoundError, match="train_mask_head"):
        load_head(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.pt"):
        load_head(tmp_path / "bad.pt")


def test_a_head_with_the_flow_cue_needs_it_and_makes_it(tmp_path):
    torch.manual_seed(0)
    cfg = dataclasses.replace(SMALL, flow_cue=True)
    head = MaskHead(cfg).eval()
    frames, sem, coarse = _inputs(n=3)
    flow = flow_cue_maps(frames, cfg.flow_cue_unit)
    assert flow.shape == coarse.shape and flow.min() >= 0 and flow.max() < 1
    # made from the frames when not given
    made = predict_masks(head, frames, sem, coarse)
    np.testing.assert_array_equal(made, predict_masks(head, frames, sem, coarse, flow=flow))
    other = predict_masks(head, frames, sem, coarse, flow=np.ones_like(flow))
    assert not np.allclose(other, predict_masks(head, frames, sem, coarse, flow=flow))
    t = [torch.from_numpy(a) for a in (sem, np.zeros((3, 3, 40, 56), np.float32))]
    with pytest.raises(ValueError, match="lacks it"):
        head(*t, torch.zeros(3, 1, 40, 56))
    with pytest.raises(ValueError, match="gives one"):
        MaskHead(SMALL)(*t, torch.zeros(3, 1, 40, 56), torch.zeros(3, 1, 40, 56))
    save_head(tmp_path / "f.pt", head, {})
    assert load_head(tmp_path / "f.pt")[0].cfg.flow_cue
    # a file from before the flow cue (no such key) is a head without it
    save_head(tmp_path / "old.pt", MaskHead(SMALL), {})
    old = torch.load(tmp_path / "old.pt", weights_only=True)
    del old["network"]["flow_cue"]
    torch.save(old, tmp_path / "old.pt")
    assert not load_head(tmp_path / "old.pt")[0].cfg.flow_cue


def test_shipped_head_fits_the_shipped_backbone():
    if not DEFAULT_HEAD_WEIGHTS.is_file():
        pytest.skip("no shipped mask-head weights")
    from segmentation.backbone import build_backbone

    head, info = load_head()
    assert head.cfg.sem_channels == sum(build_backbone().channels)
    assert info["steps"] > 0 and info["video_frames"] + info["synthetic_frames"] > 0


def test_final_masks_use_the_head_or_algorithm_1(tmp_path):
    frames, sem, coarse = _inputs()
    ev = CoarseEvidence(frames, sem, coarse)
    torch.manual_seed(0)
    head = MaskHead(SMALL).eval()
    cfg = SegmentationConfig(head=HeadConfig(threshold=0.5, min_support=None))
    prob = predict_masks(head, frames, sem, coarse)
    np.testing.assert_array_equal(final_masks(ev, cfg, head=head), prob > 0.5)
    # regions that the coarse mask does not support are dropped
    cfg.head.min_support = 0.0
    supported = np.stack(
        [supported_regions(m, c > cfg.threshold, 0.0) for m, c in zip(prob > 0.5, coarse)]
    )
    np.testing.assert_array_equal(final_masks(ev, cfg, head=head), supported)
    cfg.head.min_support = None
    # then Algorithm 1 on the head's mask: it only adds to it
    cfg.head.then_refine = True
    assert np.all(final_masks(ev, cfg, head=head)[prob > 0.5])
    # no head: Algorithm 1 on the coarse masks
    cfg = SegmentationConfig(head=HeadConfig(enabled=False))
    assert np.all(final_masks(ev, cfg)[coarse > cfg.threshold])
    # a weights file that is named must exist
    cfg = SegmentationConfig(head=HeadConfig(weights=str(tmp_path / "none.pt"), min_support=None))
    with pytest.raises(FileNotFoundError, match="none.pt"):
        final_masks(ev, cfg)
    save_head(tmp_path / "h.pt", head, {})
    cfg.head.weights = str(tmp_path / "h.pt")
    loaded = load_head(tmp_path / "h.pt")[0]
    np.testing.assert_array_equal(
        final_masks(ev, cfg), predict_masks(loaded, frames, sem, coarse) > 0.5
    )


def test_supported_regions_keep_what_the_motion_evidence_touches():
    mask = np.zeros((20, 30), bool)
    mask[2:8, 2:8] = True  # 36 px, 4 of them in the coarse mask
    mask[12:18, 20:28] = True  # 48 px, none in the coarse mask
    coarse = np.zeros_like(mask)
    coarse[6:8, 6:8] = True
    coarse[0, 29] = True  # evidence outside the mask changes nothing
    only_first = np.zeros_like(mask)
    only_first[2:8, 2:8] = True
    np.testing.assert_array_equal(supported_regions(mask, coarse, 0.0), only_first)
    np.testing.assert_array_equal(supported_regions(mask, coarse, 0.1), only_first)  # 4/36 > 0.1
    assert not supported_regions(mask, coarse, 0.2).any()
    assert not supported_regions(np.zeros_like(mask), coarse, 0.0).any()


def test_head_loss_is_lowest_for_the_truth():
    gt = torch.zeros(1, 1, 16, 16)
    gt[..., 4:12, 4:12] = 1
    right = torch.where(gt > 0, 8.0, -8.0)
    wrong = -right
    assert head_loss(right, gt, 1.0) < 0.01 < head_loss(wrong, gt, 1.0)


def _square_samples(n_samples: int, seed: int) -> list[Sample]:
    """Frames with a bright square (the object); the coarse map marks only its left half."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_samples):
        h, w = 48, 64
        frames = np.full((2, h, w, 3), 40, np.uint8)
        gt = np.zeros((2, h, w), np.float16)
        coarse = np.zeros((2, h, w), np.float16)
        for j in range(2):
            y, x = rng.integers(4, 20), rng.integers(4, 36)
            frames[j, y : y + 24, x : x + 24] = 220
            gt[j, y : y + 24, x : x + 24] = 1
            coarse[j, y : y + 24, x : x + 12] = 0.9
        sem = np.zeros((2, 6, 6, 8), np.float16)
        out.append(Sample(f"s{k}", frames, sem, coarse, gt))
    return out


def test_training_is_deterministic_and_learns_the_whole_object():
    cfg = HeadTrainConfig(steps=250, batch=4, crop=(48, 64), lr=2e-2, warmup=5, network=SMALL)
    train = _square_samples(6, 0)
    head, rec = train_head(cfg, train, [], progress=False)
    again, _ = train_head(cfg, train, [], progress=False)
    for a, b in zip(head.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)
    assert rec["history"][-1]["loss"] < rec["history"][0]["loss"]
    test = _square_samples(2, 1)
    iou_head, iou_coarse = [], []
    for s in test:
        sem = s.sem.astype(np.float32)
        prob = predict_masks(head, s.frames, sem, s.coarse.astype(np.float32))
        gt = s.gt > 0.5
        for pred, base, g in zip(prob > 0.5, s.coarse > 0.5, gt):
            iou_head.append((pred & g).sum() / (pred | g).sum())
            iou_coarse.append((base & g).sum() / (base | g).sum())
    # the coarse map covers half of each square (IoU 0.5); the head grows it to the square
    assert np.mean(iou_head) > 0.75 > 0.55 > np.mean(iou_coarse)


def test_training_uses_the_flow_cue():
    """Flat frames and empty coarse maps: only the flow cue marks the squares."""

    def samples(n, seed):
        out = []
        for s in _square_samples(n, seed):
            flat, empty = np.full_like(s.frames, 40), np.zeros_like(s.coarse)
            out.append(dataclasses.replace(s, frames=flat, coarse=empty, flow=s.gt.copy()))
        return out

    net = dataclasses.replace(SMALL, flow_cue=True)
    cfg = HeadTrainConfig(steps=250, batch=4, crop=(48, 64), lr=2e-2, warmup=5, network=net)
    head, _ = train_head(cfg, samples(6, 0), [], progress=False)
    ious = []
    for s in samples(2, 1):
        prob = predict_masks(
            head, s.frames, s.sem.astype(np.float32), s.coarse.astype(np.float32), flow=s.flow
        )
        for pred, g in zip(prob > 0.5, s.gt > 0.5):
            ious.append((pred & g).sum() / (pred | g).sum())
    assert np.mean(ious) > 0.75
    with pytest.raises(ValueError, match="no flow cue"):
        train_head(cfg, _square_samples(1, 0), [], progress=False)


def test_fold_head_names_the_missing_file(tmp_path):
    from segmentation.head import fold_head

    (tmp_path / "a.pt").write_bytes(b"x")
    assert fold_head(tmp_path, "a") == tmp_path / "a.pt"
    with pytest.raises(SystemExit, match="b.pt"):
        fold_head(tmp_path, "b")
