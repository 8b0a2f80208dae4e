import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.evaluate import camera_errors
from recon.track_sfm import TrackSfMConfig, gric, solve_on_tracks
from recon.types import Cameras, Tracks

W, H, N = 320, 180, 14


def _cameras(motion: str, focal: float, n: int = N) -> Cameras:
    """Ground-truth cameras: ``sideways`` (translation along x with a slow pan), ``orbit``
    (around a point 4 units ahead), ``rotation`` (a pan and tilt about the centre), ``still``."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        if motion == "sideways":
            R = Rotation.from_rotvec([0.0, 0.004 * i, 0.0]).as_matrix()
            centre = np.array([0.05 * i, 0.01 * i, 0.0])
        elif motion == "orbit":
            a = np.radians(1.2 * i)
            R = Rotation.from_rotvec([0.0, -a, 0.0]).as_matrix()
            centre = np.array([4.0 * np.sin(a), 0.0, 4.0 - 4.0 * np.cos(a)])
        elif motion == "rotation":
            R = Rotation.from_rotvec([0.004 * i, 0.012 * i, 0.0]).as_matrix()
            centre = np.zeros(3)
        else:
            R, centre = np.eye(3), np.zeros(3)
        T[i, :3, :3] = R
        T[i, :3, 3] = -R @ centre
    K = np.tile(np.array([[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1.0]]), (n, 1, 1))
    return Cameras(K, T, W, H, [f"{i:05d}.png" for i in range(n)])


def _tracks(cams: Cameras, n_static=1500, n_dynamic=300, noise=0.1, seed=0) -> Tracks:
    """Tracks of static points (depth 2-8 in front of camera 0) and of points drifting across the
    image at constant velocity."""
    rng = np.random.default_rng(seed)
    n, f = len(cams), cams.K[0, 0, 0]
    u = rng.uniform(5, W - 5, n_static)
    v = rng.uniform(5, H - 5, n_static)
    z = rng.uniform(2.0, 8.0, n_static)
    X = np.stack([(u - W / 2) / f * z, (v - H / 2) / f * z, z], 1)
    y = np.einsum("nij,kj->nki", cams.K @ cams.T_cam_world[:, :3, :], np.c_[X, np.ones(n_static)])
    xy_s = y[..., :2] / y[..., 2:]
    start = rng.uniform([20, 20], [W - 20, H - 20], (n_dynamic, 2))
    vel = rng.normal(0, 3.0, (n_dynamic, 2))
    xy_d = start[None] + np.arange(n)[:, None, None] * vel[None]
    xy = np.concatenate([xy_s, xy_d], 1) + rng.normal(0, noise, (n, n_static + n_dynamic, 2))
    vis = (xy[..., 0] > 0) & (xy[..., 0] < W) & (xy[..., 1] > 0) & (xy[..., 1] < H)
    return Tracks(xy.astype(np.float32), vis)


def _errors(res, gt: Cameras) -> dict:
    n = len(res.T)
    return camera_errors(Cameras(np.tile(res.K, (n, 1, 1)), res.T, W, H), gt)


def test_gric_prefers_the_simpler_model_on_equal_residuals():
    e = np.full(500, 0.3)
    assert gric(e, 0.5, d=2, k=8) < gric(e, 0.5, d=3, k=7)
    # ... and the model that explains the data when the other leaves parallax of a few sigma
    assert gric(e, 0.5, d=3, k=7) < gric(np.full(500, 2.0), 0.5, d=2, k=8)


@pytest.mark.parametrize("motion", ["sideways", "orbit"])
def test_a_translating_camera_takes_the_general_model_and_its_poses_are_right(motion):
    gt = _cameras(motion, 300.0)
    res = solve_on_tracks(_tracks(gt), W, H)
    assert res.general and res.info["motion_model"]["general_share"] >= 0.5
    assert res.registered.all()
    err = _errors(res, gt)
    assert err["rot_err_deg_median"] < 0.1, err
    assert err["tdir_err_deg_median"] < 1.0, err
    # the drifting tracks are dropped in the rounds; the static ones make the points
    assert res.info["rounds"][0]["outlier_tracks"] > 0
    assert res.reproj_px < 0.3


@pytest.mark.parametrize("motion", ["rotation", "still"])
def test_without_translation_the_homography_wins(motion):
    gt = _cameras(motion, 300.0)
    res = solve_on_tracks(_tracks(gt), W, H)
    assert not res.general  # GRIC's verdict, recorded; recon.sfm selects by the parallax explained
    assert res.info["motion_model"]["general_share"] < 0.5


@pytest.mark.parametrize("ratio", [0.6, 1.8])
def test_the_focal_length_is_estimated_not_assumed(ratio):
    gt = _cameras("orbit", ratio * W)
    res = solve_on_tracks(_tracks(gt, n_dynamic=0), W, H)
    assert res.general
    err = _errors(res, gt)
    assert err["focal_err_rel"] < 0.02, (err, res.info["rounds"])
    assert err["rot_err_deg_median"] < 0.1, err


def test_known_masks_keep_their_tracks_out():
    gt = _cameras("sideways", 300.0)
    tracks = _tracks(gt, n_dynamic=300)
    masks = np.zeros((N, H, W), bool)
    masks[:, :40, :] = True  # the top band is "dynamic": no track that touches it is used
    res = solve_on_tracks(tracks, W, H, TrackSfMConfig(), masks=masks)
    used = res.point_tracks
    on_band = (tracks.xy[..., 1] < 43) & tracks.visible
    assert not on_band[:, used].any()
    assert res.general and _errors(res, gt)["rot_err_deg_median"] < 0.3
