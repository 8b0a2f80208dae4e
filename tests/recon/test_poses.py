import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.poses import interpolate_poses, normalize_gauge
from recon.types import SparsePoints


def _poses(n, rng):
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = Rotation.from_rotvec([0.02 * i, -0.03 * i, 0.01 * i]).as_matrix()
        T[i, :3, 3] = [0.1 * i, 0.02 * i, -0.05 * i] + 0.01 * rng.normal(size=3)
    return T


def test_interpolate_poses_fills_gaps_and_holds_ends():
    T = _poses(6, np.random.default_rng(0))
    reg = np.array([False, True, True, False, True, False])
    out = interpolate_poses(T, reg)
    assert np.allclose(out[reg], T[reg])
    assert np.allclose(out[0], T[1]) and np.allclose(out[5], T[4])
    # frame 3 halfway between 2 and 4: rotation slerp midpoint, centre midpoint
    R_mid = Rotation.from_matrix(out[3, :3, :3])
    r2, r4 = Rotation.from_matrix(T[2, :3, :3]), Rotation.from_matrix(T[4, :3, :3])
    assert (R_mid * r2.inv()).magnitude() == pytest.approx((r4 * R_mid.inv()).magnitude(), abs=1e-9)
    c = lambda M: -M[:3, :3].T @ M[:3, 3]  # noqa: E731
    assert np.allclose(c(out[3]), 0.5 * (c(T[2]) + c(T[4])))
    with pytest.raises(ValueError, match="no registered frame"):
        interpolate_poses(T, np.zeros(6, bool))


def test_normalize_gauge_keeps_projections():
    rng = np.random.default_rng(1)
    T = _poses(5, rng)
    xyz = rng.normal(size=(100, 3)) + [0, 0, 8]
    pts = SparsePoints(xyz, np.zeros((100, 3), np.uint8), np.zeros(100))
    T2, pts2, scale = normalize_gauge(T, pts)
    assert np.allclose(T2[0], np.eye(4))
    for i in range(5):
        a = xyz @ T[i, :3, :3].T + T[i, :3, 3]
        b = pts2.xyz @ T2[i, :3, :3].T + T2[i, :3, 3]
        assert np.allclose(a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:])
    z = np.concatenate([pts2.xyz @ T2[i, :3, :3].T[:, 2] + T2[i, 2, 3] for i in range(5)])
    assert np.median(z) == pytest.approx(1.0, rel=0.05)
