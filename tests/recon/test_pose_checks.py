import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.pose_checks import (
    border_band,
    flow_matches,
    pair_schedule,
    static_consistency,
    static_point_residual,
    static_residual,
    track_support,
)
from tests.recon.panclip import pan_clip

K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])


def _pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _project(T, X):
    Xc = X @ T[:3, :3].T + T[:3, 3]
    x = Xc @ K.T
    return x[:, :2] / x[:, 2:3], Xc[:, 2]


def test_static_points_have_zero_residual_moving_points_do_not():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(3, 10, 200)]
    Ta, Tb = _pose([0, 0, 0], [0, 0, 0]), _pose([0.02, -0.05, 0.01], [-0.3, 0.05, 0.1])
    xa, za = _project(Ta, X)
    xb, zb = _project(Tb, X)
    assert (za > 0).all() and (zb > 0).all()
    r = static_residual(xa, xb, K, K, Ta, Tb, min_depth=2.0)
    assert r.max() < 1e-6
    # points that moved sideways between the frames leave the epipolar segment
    xb_moved, _ = _project(Tb, X + [0.0, 0.3, 0.0])
    assert np.median(static_residual(xa, xb_moved, K, K, Ta, Tb, min_depth=2.0)) > 5
    # closer than the allowed nearest depth is not explained either
    assert np.median(static_residual(xa, xb, K, K, Ta, Tb, min_depth=20.0)) > 1


def test_pure_rotation_residual_is_the_homography_transfer_error():
    rng = np.random.default_rng(1)
    Ta, Tb = _pose([0, 0, 0], [0, 0, 0]), _pose([0.0, 0.1, 0.0], [0, 0, 0])
    xa = rng.uniform([0, 0], [320, 240], (50, 2))
    H = K @ Tb[:3, :3] @ np.linalg.inv(K)
    p = np.c_[xa, np.ones(50)] @ H.T
    xb = p[:, :2] / p[:, 2:3]
    noise = rng.normal(size=(50, 2))
    r = static_residual(xa, xb + noise, K, K, Ta, Tb, min_depth=1.0)
    assert np.allclose(r, np.linalg.norm(noise, axis=1), atol=1e-9)


def test_ray_behind_second_camera_is_marked_inf():
    Ta, Tb = _pose([0, 0, 0], [0, 0, 0]), _pose([0, np.pi, 0], [0, 0, 0])  # facing backwards
    r = static_residual(np.array([[160.0, 120.0]]), np.array([[160.0, 120.0]]), K, K, Ta, Tb, 1.0)
    assert np.isinf(r).all()


def test_border_band_and_pair_schedule():
    band = border_band(10, 20, 0.2)
    assert band[0].all() and band[:, 0].all() and not band[5, 10]
    sched = pair_schedule(40, 8, 5)
    assert len(sched) == 8 and all(b - a == 5 for a, b in sched) and sched[-1][1] == 39
    assert pair_schedule(3, 8, 5) == [(0, 1), (1, 2)]


def test_flow_matches_follow_a_known_shift():
    frames, _, _, _ = pan_clip(n=2, deg_per_frame=(1.0, 0.0, 0.0))
    xa, xb = flow_matches(frames[0], frames[1])
    assert len(xa) > 200
    # R_cam_world = 1 degree about y: a point at the centre moves f * tan(1 deg) = 3.8 px right
    centre = np.linalg.norm(xa - [120, 68], axis=1) < 20
    assert np.median(xb[centre, 0] - xa[centre, 0]) == pytest.approx(
        220 * np.tan(np.radians(1.0)), abs=0.3
    )


def test_static_consistency_rejects_poses_that_follow_a_dominant_subject():
    frames, Rs, Kc, masks = pan_clip(n=8, subject_frac=0.6)
    n = len(frames)
    Ks = np.tile(Kc, (n, 1, 1))
    T_true = np.tile(np.eye(4), (n, 1, 1))
    T_true[:, :3, :3] = Rs
    T_subject = np.tile(
        np.eye(4), (n, 1, 1)
    )  # what a model of the followed subject looks like: no motion
    good = static_consistency(frames, Ks, T_true, min_depth=1.0)
    bad = static_consistency(frames, Ks, T_subject, min_depth=1.0)
    assert good["region"] == "border" and good["frac"] > 0.9
    assert bad["frac"] < 0.3
    # with masks, only static pixels are evaluated
    with_masks = static_consistency(frames, Ks, T_true, min_depth=1.0, masks=masks)
    assert with_masks["region"] == "static" and with_masks["frac"] > 0.9
    with pytest.raises(ValueError, match="static_consistency"):
        static_consistency(frames, Ks[:2], T_true, min_depth=1.0)


def test_track_support_tells_poses_that_leave_out_the_parallax():
    rng = np.random.default_rng(3)
    n = 8
    X = np.c_[rng.uniform(-3, 3, (400, 2)), rng.uniform(2, 12, 400)]  # a static scene with depth
    T = np.stack([_pose([0, 0.01 * i, 0], [-0.08 * i, 0, 0]) for i in range(n)])  # a sideways move
    xy = np.stack([_project(t, X)[0] for t in T])
    vis = np.ones(xy.shape[:2], bool)
    Ks = np.repeat(K[None], n, 0)
    # ten percent of the tracks on a moving object: neither model explains them
    xy[:, :40] += np.arange(n)[:, None, None] * np.array([0.0, 3.0])
    good = track_support(xy, vis, Ks, T, min_depth=1.0)
    assert good["fundamental"] == pytest.approx(0.9, abs=0.03)
    assert (
        good["cameras"] == pytest.approx(good["fundamental"], abs=0.03) and len(good["pairs"]) >= 2
    )
    # the same clip seen through a rotation-only model: most of the parallax is left unexplained
    rot_only = T.copy()
    rot_only[:, :3, 3] = 0
    bad = track_support(xy, vis, Ks, rot_only, min_depth=1.0)
    assert bad["fundamental"] == pytest.approx(good["fundamental"], abs=0.03)
    assert bad["cameras"] < good["cameras"] - 0.3
    none = track_support(xy[:, :5], vis[:, :5], Ks, T, min_depth=1.0)  # too few tracks per pair
    assert none["cameras"] is None and none["fundamental"] is None and none["pairs"] == []


def _tracks_of(X_of_t, poses):
    """[N, K, 2] projections of the points X_of_t(t) [K, 3] and visibility (in front)."""
    xy, vis = [], []
    for t, T in enumerate(poses):
        x, z = _project(T, X_of_t(t))
        xy.append(x)
        vis.append(z > 0)
    return np.stack(xy), np.stack(vis)


def test_static_point_residual_tells_slow_drift_from_static_points():
    """Static points fit exactly; a point moving along the camera's translation fits exactly too (a
    static point at another depth); one moving across it drifts from every static point."""
    rng = np.random.default_rng(1)
    n = 24
    step = np.array([0.03, 0.0, 0.0])  # the camera moves along x
    poses = [_pose([0, 0.004 * t, 0], -step * t) for t in range(n)]  # a slight turn as well
    X = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(3, 6, 50)]

    def sideways(t):
        return X + np.array([0.0, 0.004, 0.0]) * t**1.5  # down, speeding up

    K_all = np.repeat(K[None], n, 0)
    T_all = np.stack(poses)
    xy, vis = _tracks_of(lambda t: X, poses)
    r = static_point_residual(xy, vis, K_all, T_all, min_depth=1.0)
    assert np.nanmax(r) < 0.05
    # pure translation, the object moving with the camera at half its speed
    poses_t = [_pose([0, 0, 0], -step * t) for t in range(n)]
    xy, vis = _tracks_of(lambda t: X + 0.5 * step * t, poses_t)
    r = static_point_residual(xy, vis, K_all, np.stack(poses_t), min_depth=1.0)
    assert np.nanmax(r) < 0.05
    xy, vis = _tracks_of(sideways, poses)
    r = static_point_residual(xy, vis, K_all, T_all, min_depth=1.0)
    assert np.nanmin(r) > 1.0
    # a track seen in one frame has no residual; points at infinity under a pure rotation fit
    vis1 = vis.copy()
    vis1[1:, 0] = False
    assert np.isnan(static_point_residual(xy, vis1, K_all, T_all, min_depth=1.0)[0])
    rot = [_pose([0, 0.01 * t, 0], [0, 0, 0]) for t in range(n)]
    xy, vis = _tracks_of(lambda t: X * 1e6, rot)
    r = static_point_residual(xy, vis, K_all, np.stack(rot), min_depth=1.0)
    assert np.nanmax(r[np.isfinite(r)]) < 0.05
