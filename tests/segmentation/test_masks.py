import dataclasses

import cv2
import numpy as np
import pytest
import torch

from recon.types import Tracks, Video
from segmentation.features import FeatureConfig, WindowFeatures, video_features
from segmentation.masks import (
    SegmentationConfig,
    classify_windows,
    coarse_probabilities,
    load_classifier,
    propagate_along_tracks,
    save_classifier,
    segment_video,
    temporal_vote,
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
    wf = WindowFeatures(wf.frames, wf.ref, wf.track_ids[keep], wf.xy[keep], wf.visible[keep], wf.traj[keep], wf.sem[keep])
    out = coarse_probabilities([wf], [p[keep]], 2, 40, 60, sigma=2.0)
    assert out[0, :, :18].min() > 0.99
    assert out[0, :, 35:].max() == 0.0


def test_edge_aware_splat_stops_at_colour_edges():
    # dynamic tracks on the left third, static ones on the right third, no tracks in between;
    # the image is red up to x = 24 and blue beyond
    wf, p = _grid_window(lambda xy: (xy[:, 0] < 20).astype(float))
    keep = (wf.xy[:, 0, 0] < 20) | (wf.xy[:, 0, 0] > 40)
    wf = WindowFeatures(wf.frames, wf.ref, wf.track_ids[keep], wf.xy[keep], wf.visible[keep], wf.traj[keep], wf.sem[keep])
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
    cfg = SegmentationConfig(progress=False, features=FeatureConfig(window=8))
    masks = segment_video(video, tracks, cams, depth, cfg, model=model)
    assert masks.coarse.shape == (8, cams.height, cams.width) and masks.coarse.dtype == np.float32
    assert masks.final.shape == masks.coarse.shape and masks.final.dtype == bool
    assert np.all(masks.final[masks.coarse > cfg.threshold])  # refinement only adds to the coarse mask
    voted = segment_video(video, tracks, cams, depth, dataclasses.replace(cfg, temporal_vote=True), model=model)
    assert np.array_equal(voted.final, temporal_vote(masks.final, frames, cfg.vote_radius, cfg.vote_share))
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
    base = SegmentationConfig(progress=False, features=FeatureConfig(window=8))
    segment_video(video, tracks, cams, depth, base, model=model)
    segment_video(video, tracks, cams, depth, SegmentationConfig(progress=False, features=FeatureConfig(window=8), tracks_per_window=50), model=model)
    assert sizes[0] > 100 and 30 <= sizes[1] <= 50, sizes


def test_classify_windows_splits_large_windows(scene):
    tracks, cams, depth, _ = scene()
    wins = video_features(tracks, cams, depth, None, FeatureConfig())
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    whole = classify_windows(model, wins, max_tracks=100000)
    assert whole[0].shape == (len(wins[0]),) and ((whole[0] >= 0) & (whole[0] <= 1)).all()
    split = classify_windows(model, wins, max_tracks=50)
    assert split[0].shape == whole[0].shape


def _moving_square_clip(n=9, h=60, w=80, size=16, speed=3):
    """A textured square sliding over a textured, still background: frames and true masks."""
    rng = np.random.default_rng(0)
    bg = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 1.5)
    fg = cv2.GaussianBlur(rng.uniform(0, 255, (size, size, 3)).astype(np.float32), (0, 0), 1.0)
    frames, truth = [], []
    for t in range(n):
        f, m = bg.copy(), np.zeros((h, w), bool)
        x0, y0 = 10 + speed * t, 20
        f[y0 : y0 + size, x0 : x0 + size] = fg
        m[y0 : y0 + size, x0 : x0 + size] = True
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
        truth.append(m)
    return np.stack(frames), np.stack(truth)


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_temporal_vote_fills_a_lost_frame_and_drops_a_lone_blob():
    frames, truth = _moving_square_clip()
    masks = truth.copy()
    masks[4] = False  # the object lost in one frame
    masks[6, 45:55, 5:15] = True  # a false positive on the background in another
    out = temporal_vote(masks, frames, radius=4, share=0.5)
    assert _iou(out[4], truth[4]) > 0.8
    assert not out[6, 45:55, 5:15].any()
    assert all(_iou(out[t], truth[t]) > 0.8 for t in range(len(truth)))
    # a mask that every frame agrees on is kept as it is
    assert _iou(temporal_vote(truth, frames)[2], truth[2]) > 0.9
    # nothing to vote with
    assert np.array_equal(temporal_vote(masks[:1], frames[:1]), masks[:1])
    with pytest.raises(ValueError, match="disagree"):
        temporal_vote(masks, frames[:3])


def _square_tracks(n, size=16, speed=3, step=2):
    """Tracks on a grid over the moving square of _moving_square_clip and over the background."""
    ys, xs = np.mgrid[1:60:step, 1:80:step]
    bg = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
    fy, fx = np.mgrid[1:size:step, 1:size:step]
    fg0 = np.stack([fx.ravel() + 10, fy.ravel() + 20], -1).astype(np.float32)
    xy = np.concatenate([np.repeat(bg[None], n, 0), np.stack([fg0 + [speed * t, 0] for t in range(n)])], 1)
    vis = np.ones(xy.shape[:2], bool)
    # background tracks under the square are hidden in that frame
    inside = (xy[:, : len(bg), 0] >= 10 + speed * np.arange(n)[:, None]) & (xy[:, : len(bg), 0] < 10 + size + speed * np.arange(n)[:, None])
    inside &= (xy[:, : len(bg), 1] >= 20) & (xy[:, : len(bg), 1] < 20 + size)
    vis[:, : len(bg)] &= ~inside
    return Tracks(xy, vis), len(bg)


def test_propagation_along_tracks_spreads_an_object_seen_moving_in_part_of_the_clip():
    frames, truth = _moving_square_clip()
    n = len(frames)
    tracks, nbg = _square_tracks(n)
    masks = truth.copy()
    masks[5:] = False  # the classifier saw the square moving in the first five frames only
    masks[2, 45:55, 5:15] = True  # and a background blob in one frame
    cfg = SegmentationConfig(propagate_share=0.4, propagate_min_frames=6)
    out = propagate_along_tracks(masks, tracks, frames, cfg)
    assert all(_iou(out[t], truth[t]) > 0.7 for t in range(5, n))
    assert not out[2, 45:55, 5:15].any()  # a blob in one frame of nine stays out
    # a share above what the masks hold (5 of 9 frames) spreads nothing
    assert not propagate_along_tracks(masks, tracks, frames, dataclasses.replace(cfg, propagate_share=0.6)).any()
    # tracks shorter than propagate_min_frames are left alone
    assert not propagate_along_tracks(masks, tracks, frames, dataclasses.replace(cfg, propagate_min_frames=10)).any()
    assert not propagate_along_tracks(np.zeros_like(masks), tracks, frames, cfg).any()
    with pytest.raises(ValueError, match="disagree"):
        propagate_along_tracks(masks[:3], tracks, frames[:3], cfg)


def test_propagation_leaves_out_the_frames_where_a_track_has_drifted_off_the_object():
    frames, truth = _moving_square_clip()
    n = len(frames)
    frames[:, 42:56, 58:74] = (30, 60, 200)  # a flat blue patch of background, away from the square
    tracks, nbg = _square_tracks(n)
    bg = tracks.xy[0, :nbg]
    off_patch = ~((bg[:, 0] >= 56) & (bg[:, 0] < 76) & (bg[:, 1] >= 40) & (bg[:, 1] < 58))
    keep = np.r_[np.flatnonzero(off_patch), np.arange(nbg, tracks.xy.shape[1])]
    # tracks that follow the square for five frames, then stick to the patch (flow drifting off it)
    py, px = np.mgrid[43:55:2, 59:73:2]
    patch = np.stack([px.ravel(), py.ravel()], -1).astype(np.float32)
    on_square = patch - [47, 21]  # x 12-24, y 22-32 in the square's first frame
    drift = np.stack([on_square + [3 * t, 0] if t < 5 else patch for t in range(n)])
    xy = np.concatenate([tracks.xy[:, keep], drift], 1)
    vis = np.concatenate([tracks.visible[:, keep], np.ones(drift.shape[:2], bool)], 1)
    masks = truth.copy()
    masks[5:] = False
    cfg = SegmentationConfig(propagate_share=0.4, propagate_min_frames=6)
    gated = propagate_along_tracks(masks, Tracks(xy, vis), frames, cfg)
    ungated = propagate_along_tracks(masks, Tracks(xy, vis), frames, dataclasses.replace(cfg, propagate_colour_tol=None))
    assert ungated[5:, 44:54, 60:72].all()  # without the colour check the patch turns dynamic
    assert not gated[5:, 42:56, 58:74].any()  # its colour is not the square's: it stays static
    assert all(_iou(gated[t], truth[t]) > 0.7 for t in range(5, n))  # the square still spreads


def test_propagation_reaches_tracks_seeded_on_the_object_later_through_their_co_moving_neighbours():
    n = 12
    frames, truth = _moving_square_clip(n=n)
    tracks, nbg = _square_tracks(n)
    xy, vis = tracks.xy.copy(), tracks.visible.copy()
    vis[8:, nbg:] = False  # the square's first tracks end in frame 7
    # new tracks on the square from frame 2 on, between the first ones: inside the masks in two of
    # their ten frames, too few to be propagated by their own share
    late = xy[:, nbg:] + 1.0
    late_vis = np.zeros(late.shape[:2], bool)
    late_vis[2:] = True
    tracks = Tracks(np.concatenate([xy, late], 1), np.concatenate([vis, late_vis], 1))
    masks = truth.copy()
    masks[4:] = False  # the classifier saw the square moving in the first four frames only
    cfg = SegmentationConfig(propagate_share=0.4, propagate_min_frames=6)
    alone = propagate_along_tracks(masks, tracks, frames, cfg)
    assert not alone[8:].any()  # no propagated track is left on the square after frame 7
    co = propagate_along_tracks(masks, tracks, frames, dataclasses.replace(cfg, propagate_comotion=0.01))
    assert all(_iou(co[t], truth[t]) > 0.7 for t in range(n)), [round(_iou(co[t], truth[t]), 2) for t in range(n)]
    assert not (co & ~truth).any(axis=0)[:, :5].any()  # the still background next to it does not move with it
    assert (co & ~truth).sum() < 0.1 * truth.sum()


def test_segment_video_seeds_the_refinement_with_the_propagated_pixels(scene, monkeypatch):
    import segmentation.masks as masks_mod

    tracks, cams, depth, _ = scene(n=8)
    frames = np.random.default_rng(1).integers(0, 255, (8, cams.height, cams.width, 3), dtype=np.uint8)
    video = Video(frames, [f"{i}" for i in range(8)])
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    calls = []

    def spy(seeds, tr, fr, cfg):
        calls.append(seeds.copy())
        out = np.zeros_like(seeds)
        out[:, 2:6, 3:9] = True
        return out

    monkeypatch.setattr(masks_mod, "propagate_along_tracks", spy)
    cfg = SegmentationConfig(progress=False, features=FeatureConfig(window=8))
    off = segment_video(video, tracks, cams, depth, cfg, model=model)
    assert not calls  # off by default
    on = segment_video(video, tracks, cams, depth, dataclasses.replace(cfg, propagate=True), model=model)
    assert len(calls) == 1 and np.array_equal(calls[0], off.coarse > cfg.threshold)  # from the coarse mask
    assert on.final[:, 2:6, 3:9].all() and np.array_equal(on.coarse, off.coarse)
