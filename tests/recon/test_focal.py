import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.focal import essential_cost, focal_from_fundamentals, focal_from_homographies

W, H, F_TRUE = 400, 240, 330.0
K = np.array([[F_TRUE, 0, W / 2], [0, F_TRUE, H / 2], [0, 0, 1.0]])


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _fundamental(rng):
    R = Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix()
    t = rng.normal(size=3)
    E = _skew(t) @ R
    Ki = np.linalg.inv(K)
    return Ki.T @ E @ Ki


def test_focal_from_fundamentals_recovers_the_focal_length():
    rng = np.random.default_rng(0)
    Fs = [_fundamental(rng) for _ in range(20)]
    assert essential_cost(Fs[0], F_TRUE, W, H) < 1e-9
    f, agreement = focal_from_fundamentals(Fs, W, H)
    assert f == pytest.approx(F_TRUE, rel=0.03)  # grid resolution
    assert agreement > 0.9
    with pytest.raises(ValueError, match="no fundamental"):
        focal_from_fundamentals([], W, H)


def test_focal_from_homographies_recovers_the_focal_length():
    rng = np.random.default_rng(1)
    Hs = []
    for _ in range(6):
        R = Rotation.from_rotvec(rng.normal(scale=0.15, size=3)).as_matrix()
        Hs.append(2.0 * K @ R @ np.linalg.inv(K))  # homographies are known up to scale
    assert focal_from_homographies(Hs, W, H) == pytest.approx(F_TRUE, rel=1e-3)


def test_homographies_of_negative_scale_count_the_same():
    rng = np.random.default_rng(2)
    Hs = [
        -K @ Rotation.from_rotvec(rng.normal(scale=0.15, size=3)).as_matrix() @ np.linalg.inv(K)
        for _ in range(4)
    ]
    assert focal_from_homographies(Hs, W, H) == pytest.approx(F_TRUE, rel=1e-3)
