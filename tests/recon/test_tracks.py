"""Optical flow helpers and dense point tracks, checked against synthetic ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from recon.evaluate import query_points, track_metrics
from recon.synthetic import make_clip
from recon.tracks import (
    TrackConfig,
    compose_flow,
    compute_flow,
    compute_tracks,
    grid_points,
    masks_at_tracks,
    sample_flow,
    texture_strength,
)


def _texture(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (0, 0), 1.2)
    return np.ascontiguousarray(img)


def test_grid_points_at_pixel_centres():
    g = grid_points(427, 240, 200, 200)
    assert g.shape == (40000, 2) and g.dtype == np.float32
    assert np.allclose(g % 1, 0.5)
    assert g[:, 0].min() >= 0.5 and g[:, 0].max() <= 426.5 and g[:, 1].max() <= 239.5
    assert len(np.unique(g[:, 0])) == 200 and len(np.unique(g[:, 1])) == 200
    with pytest.raises(ValueError, match="does not fit"):
        grid_points(100, 50, 200, 10)


def test_compute_flow_recovers_a_shift():
    img = _texture()
    shifted = np.roll(img, (2, 3), axis=(0, 1))  # content moves right 3, down 2
    flow = compute_flow(img, shifted)
    assert flow.shape == (96, 128, 2) and flow.dtype == np.float32
    inner = flow[10:-10, 10:-10]
    assert np.allclose(np.median(inner.reshape(-1, 2), axis=0), [3.0, 2.0], atol=0.05)
    with pytest.raises(ValueError, match="sizes differ"):
        compute_flow(img, img[:50])
    with pytest.raises(ValueError, match="uint8"):
        compute_flow(img.astype(np.float32), img)


def test_initial_flow_finds_large_motion():
    img = _texture(seed=1)
    shifted = np.roll(img, 40, axis=1)
    init = np.zeros((96, 128, 2), np.float32)
    init[..., 0] = 38.0
    flow = compute_flow(img, shifted, init=init)
    assert abs(np.median(flow[20:-20, 50:-10, 0]) - 40.0) < 0.1
    with pytest.raises(ValueError, match="init"):
        compute_flow(img, shifted, init=init[:10])


def test_sample_flow_uses_pixel_centres():
    h, w = 20, 30
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    flow = np.stack([xx, yy], axis=-1)  # flow[v, u] = (u, v): value at centre (u + 0.5, v + 0.5)
    pts = np.array([[0.5, 0.5], [10.5, 3.5], [7.25, 12.75]], np.float32)
    assert np.allclose(sample_flow(flow, pts), pts - 0.5, atol=1e-3)
    assert sample_flow(flow, np.zeros((0, 2), np.float32)).shape == (0, 2)


def test_compose_flow_adds_translations():
    a = np.zeros((16, 16, 2), np.float32)
    a[..., 0] = 1.5
    b = np.zeros((16, 16, 2), np.float32)
    b[..., 1] = -2.0
    c = compose_flow(a, b)
    assert np.allclose(c[..., 0], 1.5) and np.allclose(c[..., 1], -2.0)


@pytest.mark.parametrize(
    "seed,motion", [(11, "sideways"), (12, "orbit"), (13, "pan"), (14, "handheld")]
)
def test_static_track_epe_below_one_pixel(seed, motion):
    clip = make_clip(seed, camera_motion=motion, num_frames=10, motion_blur_prob=0.0)
    tracks = compute_tracks(clip.video.frames, TrackConfig(grid=(40, 24)))
    gt, dynamic = clip.gt_tracks(query_points(tracks))
    m = track_metrics(tracks, gt, ~dynamic)
    assert m["pairs"] > 1000
    assert m["epe_median"] <= 1.0, m
    assert m["coverage"] >= 0.3, m  # most static points stay tracked
    assert m["visible_precision"] >= 0.9, m  # tracks marked visible really are


def test_tracks_shapes_nan_and_reseeding():
    clip = make_clip(
        15, num_frames=23, width=160, height=96, camera_motion="sideways", motion_blur_prob=0.0
    )
    cfg = TrackConfig(grid=(20, 12), window=10, min_texture=0.0)
    tr = compute_tracks(clip.video.frames, cfg)
    n, k = tr.visible.shape
    assert tr.xy.shape == (n, k, 2) and n == 23 and k >= 240
    assert np.isfinite(tr.xy[tr.visible]).all() and np.isnan(tr.xy[~tr.visible]).all()
    first = np.argmax(tr.visible, axis=0)
    assert set(np.unique(first)) <= {0, 10, 20} and (first == 0).sum() == 240
    # a track is one unbroken run of frames
    runs = np.diff(tr.visible.astype(np.int8), axis=0)
    assert ((runs == 1).sum(axis=0) + tr.visible[0]).max() == 1
    short = compute_tracks(
        clip.video.frames, TrackConfig(grid=(20, 12), window=5, max_length=5, min_texture=0.0)
    )
    assert short.visible.sum(axis=0).max() <= 5


def test_no_tracks_on_textureless_areas():
    img = _texture()
    img[:, 64:] = 128  # right half uniform
    frames = np.stack([img, img, img])
    assert texture_strength(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))[:, 80:].max() < 1e-3
    tr = compute_tracks(frames, TrackConfig(grid=(32, 24)))
    seeded = tr.xy[0][tr.visible[0]]
    assert len(seeded) > 200 and seeded[:, 0].max() < 80
    assert compute_tracks(frames, TrackConfig(grid=(32, 24), min_texture=0.0)).visible[0].all()


def test_flow_cache_is_filled_and_reused():
    clip = make_clip(16, num_frames=4, width=128, height=80, motion_blur_prob=0.0)
    cache: dict = {}
    a = compute_tracks(clip.video.frames, TrackConfig(grid=(10, 8)), flows=cache)
    assert set(cache) == {(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}
    b = compute_tracks(clip.video.frames, TrackConfig(grid=(10, 8)), flows=cache)
    assert np.array_equal(a.visible, b.visible) and np.allclose(a.xy[a.visible], b.xy[b.visible])


def test_bad_input():
    with pytest.raises(ValueError, match=r"\[N, H, W, 3\] uint8"):
        compute_tracks(np.zeros((3, 10, 10), np.uint8))
    with pytest.raises(ValueError, match=r"\[N, H, W, 3\] uint8"):
        compute_tracks(np.zeros((3, 10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="window"):
        compute_tracks(np.zeros((2, 16, 16, 3), np.uint8), TrackConfig(grid=(4, 4), window=0))
    with pytest.raises(ValueError, match="preset"):
        from recon.tracks import FlowConfig

        compute_flow(
            np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.uint8), FlowConfig(preset="slow")
        )


def test_masks_at_tracks_reads_the_pixel_under_each_visible_position():
    masks = np.zeros((2, 4, 5), bool)
    masks[0, 1, 2] = True
    masks[1, 3, 4] = True
    xy = np.array(
        [[[2.9, 1.2], [2.5, 1.5], [np.nan, np.nan]], [[9.0, 7.0], [-3.0, 1.0], [4.5, 3.5]]]
    )
    visible = np.array([[True, False, True], [True, True, True]])
    out = masks_at_tracks(masks, xy, visible)
    # frame 0: on the pixel; the same pixel but not visible; NaN reads pixel (0, 0)
    # frame 1: clamped to the corner (4, 3); clamped to column 0; on the pixel
    assert out.tolist() == [[True, False, False], [True, False, True]]
