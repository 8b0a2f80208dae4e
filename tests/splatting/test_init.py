import numpy as np
import pytest
import torch

from splatting.gaussians import activate
from splatting.init import InitConfig, backproject, init_from_depth


def scene(V=3, H=20, W=30):
    K = np.tile(np.array([[25.0, 0, 15], [0, 25.0, 10], [0, 0, 1]]), (V, 1, 1))
    T = np.tile(np.eye(4), (V, 1, 1))
    for v in range(V):
        T[v, 0, 3] = -0.1 * v
    depth = np.full((V, H, W), 4.0, np.float32)
    frames = np.random.default_rng(0).integers(0, 255, (V, H, W, 3), dtype=np.uint8)
    return frames, depth, K, T


def test_backproject_pixel_centre():
    K = np.array([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    depth = np.full((10, 10), 2.0)
    p = backproject(depth, K, np.eye(4), np.array([4]), np.array([4]))  # centre at (4.5, 4.5)
    assert np.allclose(p, [[(4.5 - 5) / 10 * 2, (4.5 - 5) / 10 * 2, 2.0]])


def test_points_lie_on_the_depth_plane_and_skip_dynamic_pixels():
    frames, depth, K, T = scene()
    conf = np.ones_like(depth)
    static = np.ones_like(depth)
    static[:, :, :15] = 0  # left half dynamic
    p = init_from_depth(frames, depth, conf, K, T, static, InitConfig(stride=2, sh_degree=1))
    a = activate(p)
    assert torch.allclose(a.means[:, 2], torch.full_like(a.means[:, 2], 4.0), atol=1e-5)
    # dynamic pixels (x < 0 in camera 0 for columns < 15) are not used: camera v sees x + 0.1 v
    assert (a.means[:, 0] > -0.01 - 1e-6).all()
    assert p["shN"].shape[1] == 3 and torch.all(a.staticness > 0.98)


def test_low_confidence_everywhere_still_seeds_the_model():
    frames, depth, K, T = scene()
    p = init_from_depth(frames, depth, np.zeros_like(depth), K, T, None, InitConfig(stride=2))
    assert p["means"].shape[0] > 100


def test_no_depth_is_an_error():
    frames, depth, K, T = scene()
    with pytest.raises(ValueError, match="no pixel"):
        init_from_depth(frames, np.zeros_like(depth), np.ones_like(depth), K, T)
