import cv2
import numpy as np
import pytest
import torch

from recon.types import Tracks, Video
from segmentation.features import FeatureConfig, WindowFeatures, video_features
from segmentation.head import HeadConfig, HeadNetConfig, MaskHead, predict_masks
from segmentation.masks import (
    SegmentationConfig,
    carried_splats,
    classify_windows,
    coarse_evidence,
    coarse_masks,
    coarse_probabilities,
    load_classifier,
    save_classifier,
    segment_video,
    track_spacing,
    window_spacing,
)
from segmentation.network import NetworkConfig, TrajectoryClassifier


def _grid_window(prob_fn, h=40, w=60, step=4):
    ys, xs = np.mgrid[step / 2 : h : step, step / 2 : w : step]
    xy = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
    k = len(xy)
    wf = WindowFeatures(
        frames=np.array([0, 1]),
        ref=1,
        track_ids=np.arange(k),
        xy=np.repeat(xy[:, None], 2, 1),
        visible=np.ones((k, 2), bool),
        traj=np.zeros((k, 2, 1), np.float32),
        sem=np.zeros((k, 1), np.float32),
    )
    return wf, prob_fn(xy).astype(np.float32)


def _subset(wf, keep):
    """The window's tracks where ``keep`` [K] is true."""
    ids, xy, vis, traj, sem = (a[keep] for a in (wf.track_ids, wf.xy, wf.visible, wf.traj, wf.sem))
    return WindowFeatures(wf.frames, wf.ref, ids, xy, vis, traj, sem)


def test_coarse_probabilities_interpolate_between_tracks():
    # left half of the tracks dynamic (p = 1), right half static (p = 0)
    wf, p = _grid_window(lambda xy: (xy[:, 0] < 30).astype(float))
    out = coarse_probabilities([wf], [p], 3, 40, 60, sigma=3.0)
    assert out.shape == (3, 40, 60) and out.dtype == np.float32
    assert out[0, :, :20].min() > 0.95 and out[0, :, 40:].max() < 0.05
    assert 0.2 < out[0, 20, 30] < 0.8  # the boundary is interpolated
    assert not out[2].any()  # a frame without tracks has no evidence
    assert ((out[0] > 0.7) == (out[1] > 0.7)).all()


def test_coarse_probabilities_are_zero_far_from_tracks():
    wf, p = _grid_window(lambda xy: np.ones(len(xy)))
    keep = wf.xy[:, 0, 0] < 20
    wf = _subset(wf, keep)
    out = coarse_probabilities([wf], [p[keep]], 2, 40, 60, sigma=2.0)
    assert out[0, :, :18].min() > 0.99
    assert out[0, :, 35:].max() == 0.0


def _still_tracks(n, xy):
    """Tracks [n frames] that stay at the points ``xy`` [K, 2], visible in every frame."""
    k = len(xy)
    return Tracks(np.repeat(xy[None], n, 0).astype(np.float32), np.ones((n, k), bool))


def _window_of(tracks, frames, ids):
    t = np.asarray(frames)
    xy = tracks.xy[t][:, ids].transpose(1, 0, 2)
    k = len(ids)
    return WindowFeatures(
        t,
        0,
        np.asarray(ids),
        xy,
        tracks.visible[t][:, ids].T,
        np.zeros((k, len(t), 1), np.float32),
        np.zeros((k, 1), np.float32),
    )


def test_carried_splats_put_each_track_once_with_its_mean_beyond_its_windows():
    tracks = _still_tracks(30, np.array([[5.0, 5.0], [15.0, 5.0], [25.0, 5.0]]))
    tracks.visible[25:, 2] = False  # track 2 ends at frame 24
    # window 0 (frames 0-9) classified tracks 0 and 1, window 1 (frames 5-14) tracks 1 and 2
    w0 = _window_of(tracks, range(0, 10), [0, 1])
    w1 = _window_of(tracks, range(5, 15), [1, 2])
    probs = [np.array([0.9, 0.2], np.float32), np.array([0.6, 0.8], np.float32)]
    splats, values = carried_splats([w0, w1], probs, tracks, frames=4)
    # each track once, in the group of the first window that classified it
    assert [len(v) for v in values] == [2, 1]
    np.testing.assert_allclose(values[0], [0.9, 0.4])  # track 1: mean of 0.2 and 0.6
    np.testing.assert_allclose(values[1], [0.8])
    # track 0 (window 0: frames 0-9) reaches frame 13; track 1 (frames 0-14) frame 18;
    # track 2 (frames 5-14) frame 18, and frame 1 before its window
    s0, s1 = splats
    seen0 = s0.frames[s0.visible[0]]
    assert seen0.min() == 0 and seen0.max() == 13
    assert s0.frames[s0.visible[1]].max() == 18
    seen2 = s1.frames[s1.visible[0]]
    assert seen2.min() == 1 and seen2.max() == 18
    # carried beyond the clip's visibility nowhere: track 2 ends at frame 24 anyway (inside 18)
    splats, _ = carried_splats([w0, w1], probs, tracks, frames=20)
    assert splats[1].frames[splats[1].visible[0]].max() == 24
    np.testing.assert_allclose(splats[0].xy[1, 3], [15.0, 5.0])


def test_carrying_puts_a_windows_decision_in_frames_it_does_not_cover():
    # a grid of tracks classified in frames 0-1 only: frame 2 has evidence when carried
    wf, p = _grid_window(lambda xy: (xy[:, 0] < 30).astype(float))
    n = 3
    tracks = Tracks(np.repeat(wf.xy[:, :1].transpose(1, 0, 2), n, 0), np.ones((n, len(p)), bool))
    frames = np.full((n, 40, 60, 3), 100, np.uint8)
    plain = coarse_masks([wf], [p], frames, SegmentationConfig(carry_frames=0), tracks)
    carried = coarse_masks([wf], [p], frames, SegmentationConfig(carry_frames=1), tracks)
    assert not plain[2].any()
    np.testing.assert_allclose(carried[2], carried[0], atol=1e-6)
    np.testing.assert_allclose(carried[:2], plain[:2], atol=1e-6)
    assert carried[2, 20, 10] > 0.95 and carried[2, 20, 50] < 0.05


def test_edge_aware_splat_stops_at_colour_edges():
    # dynamic tracks on the left third, static ones on the right third, no tracks in between;
    # the image is red up to x = 24 and blue beyond
    wf, p = _grid_window(lambda xy: (xy[:, 0] < 20).astype(float))
    keep = (wf.xy[:, 0, 0] < 20) | (wf.xy[:, 0, 0] > 40)
    wf = _subset(wf, keep)
    guide = np.zeros((2, 40, 60, 3), np.uint8)
    guide[..., :24, :] = (200, 30, 30)
    guide[..., 24:, :] = (30, 30, 200)
    kw = dict(sigma=4.0, min_weight=0.01)
    plain = coarse_probabilities([wf], [p[keep]], 2, 40, 60, **kw)
    edge = coarse_probabilities([wf], [p[keep]], 2, 40, 60, guide=guide, colour_sigma=10.0, **kw)
    # the plain splat carries the dynamic tracks' probability past the edge into the gap
    assert plain[0, 20, 26] > 0.7
    # the edge-aware one keeps it on the red side, where it is as sure as before
    assert edge[0, 20, 26] < 0.05 and edge[0, 20, 21] > 0.95
    # with one colour everywhere the edge-aware splat is the plain one
    flat = np.full_like(guide, 100)
    same = coarse_probabilities([wf], [p[keep]], 2, 40, 60, guide=flat, colour_sigma=10.0, **kw)
    np.testing.assert_allclose(same, plain, atol=1e-5)


def test_bilateral_splat_equals_the_scatter_it_defines():
    # every source pixel adds g(dy) g(dx) exp(-|lab(target) - lab(source)|^2 / (2 s^2)) times its
    # value to each target pixel of its kernel; checked by a direct loop over sources and offsets,
    # with the pairs summed in one pass and in many small ones
    from segmentation.masks import _bilateral_splat
    from segmentation.refine import lab_image

    rng = np.random.default_rng(0)
    h, w, radius, sigma, cs = 17, 23, 5, 2.0, 9.0
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    num, den = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    ys, xs = rng.integers(0, h, 12), rng.integers(0, w, 12)
    np.add.at(den, (ys, xs), 1.0)
    np.add.at(num, (ys, xs), rng.uniform(0, 1, 12).astype(np.float32))
    lab = lab_image(image).astype(np.float64)
    g = cv2.getGaussianKernel(2 * radius + 1, sigma).ravel()
    ref_a, ref_b = np.zeros((h, w)), np.zeros((h, w))
    for y, x in zip(*np.nonzero(den)):
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                if 0 <= y + dy < h and 0 <= x + dx < w:
                    d2 = ((lab[y + dy, x + dx] - lab[y, x]) ** 2).sum()
                    wgt = g[dy + radius] * g[dx + radius] * np.exp(-0.5 * d2 / cs**2)
                    ref_a[y + dy, x + dx] += wgt * num[y, x]
                    ref_b[y + dy, x + dx] += wgt * den[y, x]
    for max_entries in (1 << 20, 30):
        a, b = _bilateral_splat(num, den, image, sigma, radius, cs, max_entries=max_entries)
        np.testing.assert_allclose(a, ref_a, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(b, ref_b, rtol=1e-5, atol=1e-7)
    empty = np.zeros_like(den)
    assert not _bilateral_splat(empty, empty, image, sigma, radius, cs)[1].any()


def test_track_spacing():
    xy = np.stack(np.meshgrid(np.arange(0, 50, 5.0), np.arange(0, 30, 5.0)), -1).reshape(-1, 2)
    tracks = Tracks(np.repeat(xy[None], 3, 0).astype(np.float32), np.ones((3, len(xy)), bool))
    assert track_spacing(tracks) == pytest.approx(5.0)
    wf, _ = _grid_window(lambda p: np.zeros(len(p)), step=4)
    assert window_spacing([wf]) == pytest.approx(4.0)


def test_weights_round_trip_and_errors(tmp_path):
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    path = tmp_path / "w.pt"
    save_classifier(path, model, FeatureConfig(window=6), {"note": "test"})
    loaded, feat_cfg, info = load_classifier(path)
    assert feat_cfg.window == 6 and info["note"] == "test" and loaded.cfg.dim == 32
    x = torch.randn(1, 5, 4, loaded.traj_in[0].in_features)
    v = torch.ones(1, 5, 4, dtype=torch.bool)
    s = torch.randn(1, 5, 16)
    # weights are stored in half precision: outputs agree to that precision
    assert torch.allclose(model(x, v, s), loaded(x, v, s), atol=2e-2)
    with pytest.raises(FileNotFoundError, match="train_segmenter"):
        load_classifier(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.pt"):
        load_classifier(tmp_path / "bad.pt")


def test_segment_video_end_to_end_with_a_small_model(scene):
    tracks, cams, depth, dyn = scene(n=8)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (8, cams.height, cams.width, 3), dtype=np.uint8)
    video = Video(frames, [f"{i}" for i in range(8)])
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    cfg = SegmentationConfig(features=FeatureConfig(window=8), head=HeadConfig(enabled=False))
    masks = segment_video(video, tracks, cams, depth, cfg, model=model)
    assert masks.coarse.shape == (8, cams.height, cams.width) and masks.coarse.dtype == np.float32
    assert masks.final.shape == masks.coarse.shape and masks.final.dtype == bool
    assert np.all(
        masks.final[masks.coarse > cfg.threshold]
    )  # refinement only adds to the coarse mask
    # with a mask head the final masks are its probabilities above its threshold
    head = MaskHead(HeadNetConfig(dim=8, fine=4, dilations=(1,))).eval()
    cfg.head.enabled, cfg.head.min_support = True, None
    with_head = segment_video(video, tracks, cams, depth, cfg, model=model, head=head)
    np.testing.assert_array_equal(with_head.coarse, masks.coarse)
    sem = coarse_evidence(video, tracks, cams, depth, cfg, model=model).sem
    expected = predict_masks(head, frames, sem, masks.coarse) > cfg.head.threshold
    np.testing.assert_array_equal(with_head.final, expected)
    # what moves against the cameras is kept beside them: Algorithm 1 on the coarse masks
    assert masks.motion is None
    np.testing.assert_array_equal(with_head.motion, masks.final)
    with pytest.raises(ValueError, match="frames"):
        segment_video(Video(frames[:3], ["a", "b", "c"]), tracks, cams, depth, cfg, model=model)


def test_tracks_per_window_limits_the_classified_tracks(scene, monkeypatch):
    import segmentation.masks as masks_mod

    tracks, cams, depth, _ = scene(n=8)
    frames = np.full((8, cams.height, cams.width, 3), 128, np.uint8)
    video = Video(frames, [f"{i}" for i in range(8)])
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    sizes = []
    real = masks_mod.classify_windows

    def spy(model, windows, **kw):
        sizes.extend(len(w) for w in windows)
        return real(model, windows, **kw)

    monkeypatch.setattr(masks_mod, "classify_windows", spy)
    base = SegmentationConfig(features=FeatureConfig(window=8))
    segment_video(video, tracks, cams, depth, base, model=model)
    segment_video(
        video,
        tracks,
        cams,
        depth,
        SegmentationConfig(features=FeatureConfig(window=8), tracks_per_window=50),
        model=model,
    )
    assert sizes[0] > 100 and 30 <= sizes[1] <= 50, sizes


def test_classify_windows_splits_large_windows(scene):
    tracks, cams, depth, _ = scene()
    wins = video_features(tracks, cams, depth, None, FeatureConfig())
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    whole = classify_windows(model, wins, max_tracks=100000)
    assert whole[0].shape == (len(wins[0]),) and ((whole[0] >= 0) & (whole[0] <= 1)).all()
    split = classify_windows(model, wins, max_tracks=50)
    assert len(wins[0]) > 100 and split[0].shape == whole[0].shape
    # each slice of 50 tracks is classified on its own, and the slices together cover the window
    wf = wins[0]
    for s in range(0, len(wf), 50):
        with torch.no_grad():
            logits = model(
                *(torch.from_numpy(a[s : s + 50])[None] for a in (wf.traj, wf.visible, wf.sem))
            )
        assert np.allclose(split[0][s : s + 50], torch.sigmoid(logits[0]).numpy(), atol=1e-6)
    assert not np.allclose(
        split[0], whole[0], atol=1e-4
    )  # the tracks of a call attend to each other


def test_coarse_evidence_classifies_window_by_window_as_the_whole_clip_would(scene):
    """The masks stage drops each window's features once it is classified: the coarse maps are
    those of all the windows' features classified together."""
    tracks, cams, depth, _ = scene(n=14)
    frames = np.random.default_rng(0).integers(0, 255, (14, cams.height, cams.width, 3), np.uint8)
    video = Video(frames, [f"{i}" for i in range(14)])
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    cfg = SegmentationConfig(features=FeatureConfig(window=6, stride=3), carry_frames=2)
    ev = coarse_evidence(video, tracks, cams, depth, cfg, model=model)
    wins = video_features(tracks, cams, depth, ev.sem, cfg.features)
    assert len(wins) >= 3
    whole = coarse_masks(wins, classify_windows(model, wins), frames, cfg, tracks)
    np.testing.assert_array_equal(ev.coarse, whole)
    assert ev.coarse.max() > 0
