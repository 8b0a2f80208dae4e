import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.rotation_model import far_shell_points, fit_rotation_model, rotation_residuals
from tests.recon.panclip import pan_clip


def _rot_err(R_est, Rs):
    return [
        np.degrees(Rotation.from_matrix(R_est[i] @ (Rs[i] @ Rs[0].T).T).magnitude())
        for i in range(len(Rs))
    ]


def test_rotations_and_focal_from_a_pan():
    frames, Rs, K, _ = pan_clip(n=8)
    R, f, info, pairs = fit_rotation_model(frames)
    assert R.shape == (8, 3, 3) and np.allclose(R[0], np.eye(3))
    # a 10-degree pan constrains the focal length weakly: DIS flow bias alone moves it ~4.5%
    assert f == pytest.approx(K[0, 0], rel=0.06)
    assert max(_rot_err(R, Rs)) < 0.5
    assert info["focal_source"] == "estimated" and info["inlier_frac"] > 0.9
    a, b, xa, xb = pairs[0]
    Kf = np.array([[f, 0, K[0, 2]], [0, f, K[1, 2]], [0, 0, 1]])
    assert np.median(rotation_residuals(xa, xb, R[a], R[b], Kf)) < 0.5


def test_given_focal_is_kept_and_small_rotation_uses_the_prior():
    frames, Rs, K, _ = pan_clip(n=5)
    R, f, info, _ = fit_rotation_model(frames, focal=K[0, 0])
    assert f == K[0, 0] and info["focal_source"] == "given" and max(_rot_err(R, Rs)) < 0.5
    still, _, _, _ = pan_clip(n=3, deg_per_frame=(0.2, 0.0, 0.0))
    _, f2, info2, _ = fit_rotation_model(still, focal_prior=123.0)
    assert f2 == pytest.approx(123.0) and info2["focal_source"].startswith("prior")


def test_far_shell_points_project_back_to_their_pixels():
    frames, Rs, K, masks = pan_clip(n=3, subject_frac=0.4)
    xyz, rgb, frame, xy = far_shell_points(frames, Rs, K, masks=masks, radius=5.0, step=20)
    assert np.allclose(np.linalg.norm(xyz, axis=1), 5.0)
    for i in np.unique(frame):
        sel = frame == i
        p = xyz[sel] @ Rs[i].T @ K.T
        assert np.allclose(p[:, :2] / p[:, 2:], xy[sel], atol=1e-6)
        ix = (xy[sel] - 0.5).astype(int)
        assert not masks[i][ix[:, 1], ix[:, 0]].any()  # no shell point on the moving subject
    assert rgb.dtype == np.uint8 and len(rgb) == len(xyz)
