"""Dense depth from cameras and flow, checked against synthetic ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from recon.depth import DepthConfig, estimate_depth, fill_depth
from recon.evaluate import depth_abs_rel
from recon.synthetic import make_clip
from recon.tracks import compute_tracks, grid_points
from recon.types import Cameras

# translating cameras, one or two moving objects of moderate size
MODERATE = dict(
    num_frames=10, object_count=(1, 2), object_size_range=(0.08, 0.4), motion_blur_prob=0.0
)


@pytest.fixture(scope="module")
def translating():
    out = []
    for seed, motion in [(21, "sideways"), (22, "orbit"), (23, "forward")]:
        clip = make_clip(seed, camera_motion=motion, **MODERATE)
        out.append((clip, estimate_depth(clip.video.frames, clip.cameras)))
    return out


@pytest.mark.slow
def test_abs_rel_on_static_pixels(translating):
    everywhere = []
    for clip, depth in translating:
        static = ~clip.video.gt_masks
        assert depth.depth.shape == clip.depth.shape and depth.depth.dtype == np.float32
        assert depth.confidence.min() >= 0 and depth.confidence.max() <= 1
        confident = static & (depth.confidence > 0)
        assert confident.sum() > 0.5 * static.sum()
        assert depth_abs_rel(depth.depth, clip.depth, confident) <= 0.10
        everywhere.append(depth_abs_rel(depth.depth, clip.depth, static))  # holes filled
    assert (depth.depth > 0).all()
    assert np.mean(everywhere) <= 0.10, everywhere


def test_confidence_ranks_errors(translating):
    clip, depth = translating[0]
    static = ~clip.video.gt_masks
    ok = static & (depth.depth > 0)
    s = np.median(clip.depth[ok] / depth.depth[ok])
    err = np.abs(s * depth.depth - clip.depth) / clip.depth
    high = static & (depth.confidence > 0.5)
    low = static & (depth.confidence < 0.1)
    assert err[high].mean() < err[low].mean()


def test_masks_exclude_moving_pixels():
    clip = make_clip(24, camera_motion="sideways", **{**MODERATE, "width": 213, "height": 120})
    masks = clip.video.gt_masks
    assert masks.any()
    raw = estimate_depth(
        clip.video.frames, clip.cameras, DepthConfig(fill_holes=False), masks=masks
    )
    assert (raw.confidence[masks] == 0).all() and (raw.depth[masks] == 0).all()
    assert (raw.depth[raw.confidence == 0] == 0).all() and (raw.confidence > 0).any()
    filled = fill_depth(raw.depth[0], raw.confidence[0] > 0)  # what fill_holes does per frame
    assert (filled > 0).all() and np.array_equal(
        filled[raw.confidence[0] > 0], raw.depth[0][raw.confidence[0] > 0]
    )


@pytest.mark.parametrize("motion", ["pan", "static"])
def test_rotation_only_gives_far_constant_with_no_confidence(motion):
    clip = make_clip(25, camera_motion=motion, jitter_prob=0.0, width=160, height=96, num_frames=6)
    d = estimate_depth(clip.video.frames, clip.cameras, DepthConfig(offsets=(1, 2)))
    assert (d.confidence == 0).all()
    assert np.all(d.depth == DepthConfig().far_depth)
    shell = Cameras(clip.cameras.K, clip.cameras.T_cam_world, 160, 96, info={"far_depth": 2.5})
    assert np.all(estimate_depth(clip.video.frames, shell, DepthConfig(offsets=(1,))).depth == 2.5)


def test_exact_flow_gives_exact_depth():
    clip = make_clip(26, camera_motion="sideways", width=96, height=64, num_frames=5, num_objects=0)
    n, h, w = clip.depth.shape
    grid = grid_points(w, h, w, h)
    flows = {}
    for i in range(n):
        gt, _ = clip.gt_tracks(np.concatenate([np.full((len(grid), 1), i), grid], axis=1))
        for j in range(n):
            if j != i:
                flows[(i, j)] = (gt.xy[j] - grid).reshape(h, w, 2).astype(np.float32)
    d = estimate_depth(clip.video.frames, clip.cameras, DepthConfig(offsets=(1, 2, 4)), flows=flows)
    confident = d.confidence > 0
    assert confident.mean() > 0.5
    rel = np.abs(d.depth - clip.depth) / clip.depth  # no scale alignment: the cameras are metric
    assert np.median(rel[confident]) < 0.005


def test_flows_from_tracks_are_reused():
    clip = make_clip(
        27, camera_motion="sideways", width=128, height=80, num_frames=4, motion_blur_prob=0.0
    )
    cache: dict = {}
    compute_tracks(clip.video.frames, flows=cache)
    cfg = DepthConfig(offsets=(1, 2))
    a = estimate_depth(clip.video.frames, clip.cameras, cfg, flows=cache)
    b = estimate_depth(clip.video.frames, clip.cameras, cfg)
    assert np.allclose(a.depth, b.depth) and np.allclose(a.confidence, b.confidence)


def test_fill_depth():
    depth = np.full((40, 60), 4.0, np.float32)
    valid = np.ones_like(depth, bool)
    valid[10:30, 20:50] = False
    assert np.allclose(fill_depth(np.where(valid, depth, 0), valid), 4.0, rtol=1e-4)
    ramp = np.exp(np.linspace(0, 1, 60, dtype=np.float32))[None].repeat(
        40, axis=0
    )  # log depth linear
    filled = fill_depth(np.where(valid, ramp, 0), valid)
    assert np.abs(filled - ramp).max() / ramp.min() < 0.02
    assert np.array_equal(fill_depth(depth, np.zeros_like(valid)), depth)


def test_bad_input():
    clip = make_clip(28, width=64, height=48, num_frames=3)
    frames, cams = clip.video.frames, clip.cameras
    with pytest.raises(ValueError, match="uint8"):
        estimate_depth(frames.astype(np.float32), cams)
    with pytest.raises(ValueError, match="cameras"):
        estimate_depth(frames[:2], cams)
    with pytest.raises(ValueError, match="scaled"):
        estimate_depth(frames, Cameras(cams.K, cams.T_cam_world, 128, 96))
    with pytest.raises(ValueError, match="masks"):
        estimate_depth(frames, cams, masks=np.zeros((3, 10, 10), bool))
    with pytest.raises(ValueError, match="offsets"):
        estimate_depth(frames, cams, DepthConfig(offsets=(0,)))
