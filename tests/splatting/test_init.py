import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from recon.projection import backproject
from splatting.gaussians import activate
from splatting.init import InitConfig, init_from_depth, off_mask


def scene(V=3, H=20, W=30):
    K = np.tile(np.array([[25.0, 0, 15], [0, 25.0, 10], [0, 0, 1]]), (V, 1, 1))
    T = np.tile(np.eye(4), (V, 1, 1))
    for v in range(V):
        T[v, 0, 3] = -0.1 * v
    depth = np.full((V, H, W), 4.0, np.float32)
    frames = np.random.default_rng(0).integers(0, 255, (V, H, W, 3), dtype=np.uint8)
    return frames, depth, K, T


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


def test_off_mask_drops_points_seen_through_a_dynamic_pixel_in_any_view():
    frames, depth, K, T = scene()
    dynamic = np.zeros(depth.shape, bool)
    dynamic[2, 5:10, 20:26] = True  # a moving thing in the last view only
    # pixel (u, v) of view v at depth 4 -> the world point that view sees there
    on_object = backproject(depth[2], K[2], T[2], np.array([22]), np.array([7]))
    elsewhere = backproject(depth[0], K[0], T[0], np.array([3]), np.array([15]))
    behind = np.array([[0.0, 0.0, -5.0]])  # behind every camera: never seen, kept
    outside = np.array([[40.0, 0.0, 4.0]])  # outside every image: kept
    keep = off_mask(np.concatenate([on_object, elsewhere, behind, outside]), K, T, dynamic)
    assert keep.tolist() == [False, True, True, True]
    assert off_mask(on_object, K, T, np.zeros_like(dynamic)).all()


def test_initial_scales_are_the_rms_neighbour_spacing_with_its_log_taken_in_float64():
    frames, depth, K, T = scene(V=1, H=60, W=80)
    depth = depth * (1 + np.linspace(0, 1, 80, dtype=np.float32))[None, None, :]  # spacing varies
    cfg = InitConfig(stride=1, max_points=10**6)
    p = init_from_depth(frames, depth, np.ones_like(depth), K, T, None, cfg)
    vs, us = np.mgrid[0:60, 0:80].reshape(2, -1)  # the order the pixels are taken in
    xyz = backproject(depth[0], K[0], T[0], us, vs)
    dist, _ = cKDTree(xyz).query(xyz, k=cfg.scale_neighbours + 1)
    d = np.sqrt((dist[:, 1:] ** 2).mean(axis=1))
    d = np.clip(d, np.percentile(d, 1) + 1e-9, np.percentile(d, 99))
    assert p["means"].shape == (60 * 80, 3)
    assert np.array_equal(p["means"].numpy(), xyz.astype(np.float32))
    # bit for bit: the log is taken in numpy in float64 (torch's threaded CPU log is not used)
    assert np.array_equal(
        p["scales"].numpy(), np.repeat(np.log(d)[:, None], 3, axis=1).astype(np.float32)
    )
