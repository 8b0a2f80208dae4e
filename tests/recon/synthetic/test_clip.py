"""Synthetic clips: shapes, determinism, options, and consistency of the ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from recon.synthetic import CAMERA_MOTIONS, OBJECT_KINDS, SyntheticConfig, make_clip, write_clip
from recon.types import Cameras

SMALL = dict(width=160, height=96, num_frames=6)
CLEAN = dict(
    noise_max=0.0,
    jpeg_prob=0.0,
    shadow_prob=0.0,
    motion_blur_prob=0.0,
    exposure_max=0.0,
    vignette_max=0.0,
)


def test_shapes_and_types():
    clip = make_clip(0, **SMALL)
    n, h, w = 6, 96, 160
    assert clip.video.frames.shape == (n, h, w, 3) and clip.video.frames.dtype == np.uint8
    assert clip.video.gt_masks.shape == (n, h, w) and clip.video.gt_masks.dtype == bool
    assert clip.static_frames.shape == (n, h, w, 3) and clip.static_frames.dtype == np.uint8
    for d in (clip.depth, clip.static_depth):
        assert d.shape == (n, h, w) and d.dtype == np.float32
        assert np.isfinite(d).all() and (d > 0).all()
    assert clip.cameras.K.shape == (n, 3, 3) and clip.cameras.T_cam_world.shape == (n, 4, 4)
    assert (clip.cameras.width, clip.cameras.height) == (w, h)
    assert clip.cameras.info["motion"] in CAMERA_MOTIONS
    k = clip.tracks.xy.shape[1]
    assert clip.tracks.xy.shape == (n, k, 2) and clip.tracks.visible.shape == (n, k)
    assert clip.track_dynamic.shape == (k,) and k == 40 * 24
    assert len(clip.video.names) == n


def test_deterministic_by_seed():
    a, b, c = make_clip(3, **SMALL), make_clip(3, **SMALL), make_clip(4, **SMALL)
    assert np.array_equal(a.video.frames, b.video.frames)
    assert np.array_equal(a.video.gt_masks, b.video.gt_masks)
    assert np.array_equal(a.cameras.T_cam_world, b.cameras.T_cam_world)
    assert np.array_equal(a.tracks.visible, b.tracks.visible)
    assert not np.array_equal(a.video.frames, c.video.frames)


def test_overrides_and_bad_options():
    clip = make_clip(
        1, SyntheticConfig(width=128, height=64, num_frames=3), num_objects=2, camera_motion="pan"
    )
    assert clip.video.frames.shape == (3, 64, 128, 3)
    assert clip.info["camera"]["motion"] == "pan" and len(clip.info["objects"]) <= 2
    with pytest.raises(ValueError, match="unknown option"):
        make_clip(0, nonsense=1)
    with pytest.raises(ValueError, match="camera_motion"):
        make_clip(0, camera_motion="teleport", **SMALL)
    with pytest.raises(ValueError, match="focal_range"):
        make_clip(0, focal_range=(2.0, 1.0), **SMALL)
    with pytest.raises(ValueError, match="object_kinds"):
        make_clip(0, object_kinds=("dragon",), **SMALL)
    with pytest.raises(ValueError, match="follow"):
        make_clip(0, camera_motion="follow", num_objects=0, **SMALL)


@pytest.mark.parametrize("motion", CAMERA_MOTIONS)
def test_camera_motions(motion):
    clip = make_clip(5, camera_motion=motion, jitter_prob=0.0, **SMALL)
    centres = clip.cameras.T_world_cam[:, :3, 3]
    rotations = clip.cameras.T_cam_world[:, :3, :3]
    moved = np.linalg.norm(centres - centres[0], axis=1).max()
    turned = max(np.abs(R - rotations[0]).max() for R in rotations)
    if motion == "static":
        assert moved == 0 and turned == 0
    elif motion == "pan":
        assert moved < 1e-9 and turned > 0
    elif motion == "handheld":
        assert moved > 0 and turned > 0
    else:
        assert moved > 1e-3
    for R in rotations:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_every_object_kind_renders():
    for kind in OBJECT_KINDS:
        clip = make_clip(2, object_kinds=(kind,), num_objects=1, **SMALL)
        assert clip.info["objects"] and clip.info["objects"][0]["kind"] == kind
        assert clip.video.gt_masks.any(), kind


def test_masks_are_the_moving_objects():
    clip = make_clip(6, **SMALL, **CLEAN)
    mask = clip.video.gt_masks
    assert mask.any() and not mask.all()
    assert np.array_equal(mask, clip.depth < clip.static_depth)
    assert np.array_equal(clip.depth[~mask], clip.static_depth[~mask])
    # away from the objects (beyond the lens blur) the frame is the static render
    far = np.stack([cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 3) > 4 for m in mask])
    diff = np.abs(clip.video.frames.astype(int) - clip.static_frames.astype(int)).max(axis=-1)
    assert diff[far].max() <= 1
    assert diff[mask].mean() > 2  # the objects are really there


def _unproject_static(clip, frame: int, xy: np.ndarray) -> np.ndarray:
    """World points [K, 3] of pixel centres xy [K, 2] in ``frame`` using the GT depth."""
    u, v = (xy[:, 0] - 0.5).astype(int), (xy[:, 1] - 0.5).astype(int)
    z = clip.static_depth[frame][v, u].astype(np.float64)
    rays = np.linalg.inv(clip.cameras.K[frame]) @ np.vstack([xy.T, np.ones(len(xy))])
    return (clip.cameras.T_world_cam[frame] @ np.vstack([rays * z, np.ones(len(xy))]))[:3].T


def _project(cameras: Cameras, frame: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Xc = (cameras.T_cam_world[frame] @ np.vstack([X.T, np.ones(len(X))]))[:3]
    p = cameras.K[frame] @ Xc
    return (p[:2] / p[2]).T, Xc[2]


@pytest.mark.parametrize("motion", ["sideways", "orbit", "follow"])
def test_gt_tracks_follow_the_geometry(motion):
    clip = make_clip(7, camera_motion=motion, **SMALL)
    tr, dyn = clip.tracks, clip.track_dynamic
    q = tr.xy[0]
    assert np.allclose(q, np.round(q - 0.5) + 0.5)  # queries at pixel centres
    static = ~dyn & tr.visible[0]
    X = _unproject_static(clip, 0, q[static])
    for t in range(len(clip.cameras)):
        xy, z = _project(clip.cameras, t, X)
        vis = tr.visible[t][static]
        assert np.abs(xy[vis] - tr.xy[t][static][vis]).max() < 1e-2
        # GT depth at a visible track is the track's depth; invisible in-frame points are occluded
        u, v = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
        inside = (u >= 0) & (u < 160) & (v >= 0) & (v < 96) & (z > 0)
        d = clip.depth[t][v.clip(0, 95), u.clip(0, 159)]
        assert np.median(np.abs(d[vis] - z[vis]) / z[vis]) < 0.01
        hidden = inside & ~vis
        if hidden.any():
            assert np.mean(d[hidden] < z[hidden] * 0.99) > 0.9
    # visible dynamic tracks lie on the dynamic masks (grown by a pixel: a track near the
    # silhouette can sit in a pixel whose centre is just off the object)
    for t in range(len(clip.cameras)):
        xy = tr.xy[t][tr.visible[t] & dyn]
        grown = cv2.dilate(clip.video.gt_masks[t].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert grown[xy[:, 1].astype(int).clip(0, 95), xy[:, 0].astype(int).clip(0, 159)].all()


def test_gt_tracks_of_arbitrary_queries():
    clip = make_clip(8, **SMALL)
    queries = np.array([[2, 10.5, 20.5], [5, 80.25, 40.75]])
    tr, dyn = clip.gt_tracks(queries)
    assert tr.xy.shape == (6, 2, 2) and dyn.shape == (2,)
    assert np.allclose(tr.xy[2, 0], [10.5, 20.5], atol=1e-3) and tr.visible[2, 0]
    assert np.allclose(tr.xy[5, 1], [80.25, 40.75], atol=1e-3) and tr.visible[5, 1]
    with pytest.raises(ValueError, match="K, 3"):
        clip.gt_tracks(np.zeros((4, 2)))


def test_write_clip(tmp_path):
    clip = make_clip(9, **SMALL)
    out = write_clip(clip, tmp_path / "scene")
    images = sorted((out / "images").glob("*.png"))
    masks = sorted((out / "masks").glob("*.png"))
    assert [p.name for p in images] == [f"{i:05d}.png" for i in range(6)] == [p.name for p in masks]
    img = cv2.imread(str(images[2]))[..., ::-1]
    assert np.array_equal(img, clip.video.frames[2])
    m = cv2.imread(str(masks[2]), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(m)) <= {0, 255} and np.array_equal(m == 255, clip.video.gt_masks[2])
    cams = Cameras.load(out / "gt" / "cameras.json")
    assert np.allclose(cams.T_cam_world, clip.cameras.T_cam_world)
    with np.load(out / "gt" / "depth.npz") as d:
        assert np.array_equal(d["depth"], clip.depth)
    assert len(list((out / "gt" / "static").glob("*.png"))) == 6


def test_never_seen_is_the_background_that_no_frame_shows():
    # a static camera and an object that does not move: nothing it covers is ever revealed
    still = make_clip(
        11,
        camera_motion="static",
        num_objects=1,
        object_speed_range=(0.001, 0.001),
        jitter_prob=0.0,
        **SMALL,
        **CLEAN,
    )
    hidden = still.never_seen()
    masks = still.video.gt_masks
    assert hidden.shape == masks.shape and masks.any()
    assert not (hidden & ~masks).any()  # only pixels under a moving object can be hidden
    assert hidden.sum() >= 0.8 * masks.sum()  # (its outline may still change a little)
    # a fast object under a translating camera reveals most of what it covers
    moving = make_clip(
        11,
        camera_motion="sideways",
        num_objects=1,
        object_speed_range=(8.0, 8.0),
        **SMALL,
        **CLEAN,
    )
    hidden, masks = moving.never_seen(), moving.video.gt_masks
    assert masks.any() and not (hidden & ~masks).any()
    assert hidden.sum() < 0.5 * masks.sum()


def test_object_static_fit_is_large_under_a_still_camera():
    """With a still camera a static point stays put, so a moving object is as far from one as it
    moves; one value per object of info["objects"]."""
    fits = []
    for seed in (0, 1):
        clip = make_clip(
            seed,
            camera_motion="static",
            num_objects=2,
            object_speed_range=(4.0, 6.0),
            object_size_range=(0.3, 0.4),
            **{**SMALL, "num_frames": 10},
        )
        fit = clip.object_static_fit(step=4)
        assert len(fit) == len(clip.info["objects"])
        fits += [f for f in fit if f is not None]
    assert fits and min(fits) > 2.0
