import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.evaluate import camera_errors
from recon.sfm import CameraConfig, estimate_cameras, register_backend
from recon.track_ba import TrackBAConfig, refine_with_tracks, select_tracks
from recon.types import Cameras, SparsePoints, Tracks, Video

W, H, F, N = 320, 180, 300.0, 12


def _orbit(n=N, step_deg=0.8, radius=4.0):
    """Cameras orbiting the point (0, 0, radius) and looking at it."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = np.radians(step_deg * i)
        R = Rotation.from_rotvec([0.0, -a, 0.0]).as_matrix()  # world -> camera
        centre = np.array([radius * np.sin(a), 0.0, radius - radius * np.cos(a)])
        T[i, :3, :3] = R
        T[i, :3, 3] = -R @ centre
    K = np.tile(np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]]), (n, 1, 1))
    return Cameras(K, T, W, H, [f"{i:05d}.png" for i in range(n)], {"path": "fixed_focal"})


def _scene(cams, n_static=1500, n_dynamic=200, seed=0):
    """Tracks of static points (depth 2-8) and of points that drift across the image."""
    rng = np.random.default_rng(seed)
    n = len(cams)
    u = rng.uniform(10, W - 10, n_static)
    v = rng.uniform(10, H - 10, n_static)
    z = rng.uniform(2.0, 8.0, n_static)
    X = np.stack([(u - W / 2) / F * z, (v - H / 2) / F * z, z], 1)  # seen from camera 0 (identity)
    Xh = np.concatenate([X, np.ones((n_static, 1))], 1)
    y = np.einsum("nij,kj->nki", cams.K @ cams.T_cam_world[:, :3, :], Xh)
    xy_s = y[..., :2] / y[..., 2:]
    start = rng.uniform([20, 20], [W - 20, H - 20], (n_dynamic, 2))
    vel = rng.normal(0, 3.0, (n_dynamic, 2))
    xy_d = start[None] + np.arange(n)[:, None, None] * vel[None]
    xy = np.concatenate([xy_s, xy_d], 1) + rng.normal(0, 0.1, (n, n_static + n_dynamic, 2))
    vis = (xy[..., 0] > 0) & (xy[..., 0] < W) & (xy[..., 1] > 0) & (xy[..., 1] < H)
    return Tracks(xy.astype(np.float32), vis)


def _bas_relief(cams, factor=0.94):
    """The SfM failure the refinement targets: rotations off by a few percent, same centres."""
    T = cams.T_cam_world.copy()
    for i in range(len(T)):
        R = T[i, :3, :3]
        c = -R.T @ T[i, :3, 3]
        Rn = Rotation.from_rotvec(Rotation.from_matrix(R).as_rotvec() * factor).as_matrix()
        T[i, :3, :3] = Rn
        T[i, :3, 3] = -Rn @ c
    return Cameras(cams.K.copy(), T, W, H, list(cams.names), dict(cams.info))


def test_refinement_recovers_rotations_despite_moving_tracks():
    gt = _orbit()
    tracks = _scene(gt)
    bad = _bas_relief(gt)
    err_bad = camera_errors(bad, gt)["rot_err_deg_max"]
    assert err_bad > 0.3
    new, pts, info = refine_with_tracks(bad, tracks, cfg=TrackBAConfig(max_tracks=1000))
    assert info["accepted"], info
    err_new = camera_errors(new, gt)["rot_err_deg_max"]
    assert err_new < 0.2 * err_bad, (err_bad, err_new)
    before, after = info["median_error_px"]
    assert after < before
    # the points are the refined static tracks, in the SfM gauge: first camera, median depth 1
    assert np.allclose(new.T_cam_world[0], np.eye(4), atol=1e-9)
    assert 100 < len(pts) <= 1000 and pts.obs_frame is not None
    z = pts.xyz[:, 2]
    assert np.median(z) == pytest.approx(1.0, rel=0.2)
    assert (pts.error <= TrackBAConfig().max_point_error_px).all()


def test_refinement_keeps_the_cameras_when_it_would_move_them_too_far():
    gt = _orbit()
    tracks = _scene(gt)
    bad = _bas_relief(gt)
    new, pts, info = refine_with_tracks(
        bad, tracks, cfg=TrackBAConfig(max_tracks=500, max_rotation_change_deg=0.01)
    )
    assert not info["accepted"] and "moved" in info["reason"]
    assert new is bad and pts is None


def test_too_few_tracks_and_masked_tracks():
    gt = _orbit()
    tracks = _scene(gt, n_static=30, n_dynamic=0)
    new, pts, info = refine_with_tracks(gt, tracks)
    assert new is gt and pts is None and "too few tracks" in info["reason"]
    with pytest.raises(ValueError, match="tracks for"):
        refine_with_tracks(_orbit(n=5), tracks)
    # tracks that cross a known dynamic pixel are not used
    tracks = _scene(gt, n_static=300, n_dynamic=100)
    masks = np.zeros((N, H, W), bool)
    masks[:, :, : W // 2] = True
    ids = select_tracks(tracks, masks, TrackBAConfig(mask_dilate_px=0))
    xy = tracks.xy[:, ids]
    assert len(ids) > 0 and (xy[..., 0][tracks.visible[:, ids]] >= W // 2).all()
    assert len(select_tracks(tracks, None, TrackBAConfig(max_tracks=50))) == 50


class _BasReliefBackend:
    """A camera backend that returns the orbit with its rotations slightly off."""

    def estimate(self, video, cfg, *, masks, workdir, progress):
        return _bas_relief(_orbit()), SparsePoints.empty()


def test_estimate_cameras_refines_sfm_paths_given_tracks():
    register_backend("test-bas-relief", _BasReliefBackend)
    video = Video(np.zeros((N, H, W, 3), np.uint8), [f"{i:05d}.png" for i in range(N)])
    tracks = _scene(_orbit())
    cfg = CameraConfig(backend="test-bas-relief", track_ba=TrackBAConfig(max_tracks=800))
    plain, pts0 = estimate_cameras(video, cfg)
    refined, pts = estimate_cameras(video, cfg, tracks=tracks)
    assert "track_ba" not in plain.info and len(pts0) == 0
    assert refined.info["track_ba"]["accepted"] and len(pts) > 100
    gt = _orbit()
    assert (
        camera_errors(refined, gt)["rot_err_deg_max"]
        < 0.2 * camera_errors(plain, gt)["rot_err_deg_max"]
    )
    off = CameraConfig(backend="test-bas-relief", track_ba=TrackBAConfig(enabled=False))
    same, _ = estimate_cameras(video, off, tracks=tracks)
    assert np.allclose(same.T_cam_world, plain.T_cam_world)


def test_refinement_reports_how_much_more_of_the_tracks_it_explains():
    gt = _orbit()
    tracks = _scene(gt)
    # translations turned 20 degrees about the vertical: the far points still fit, the near ones not
    bad = Cameras(gt.K.copy(), gt.T_cam_world.copy(), W, H, list(gt.names), dict(gt.info))
    turn = Rotation.from_rotvec([0.0, np.radians(20.0), 0.0]).as_matrix()
    for i in range(len(bad)):
        R = bad.T_cam_world[i, :3, :3]
        c = -R.T @ bad.T_cam_world[i, :3, 3]
        bad.T_cam_world[i, :3, 3] = -R @ (turn @ c)
    new, pts, info = refine_with_tracks(bad, tracks, cfg=TrackBAConfig(max_tracks=1000))
    assert info["accepted"], info
    before, after = info["inlier_share"]
    assert after > before + TrackBAConfig().min_inlier_gain and after > 0.8
    assert (
        camera_errors(new, gt)["tdir_err_deg_median"]
        < 0.5 * camera_errors(bad, gt)["tdir_err_deg_median"]
    )
