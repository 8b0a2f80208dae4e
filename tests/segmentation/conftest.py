"""A tiny analytic dynamic scene: static 3D points, one moving cluster, known cameras and depth."""

from __future__ import annotations

import numpy as np
import pytest

from recon.types import Cameras, Depth, Tracks


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def make_scene(
    *,
    n: int = 10,
    width: int = 320,
    height: int = 240,
    world_scale: float = 1.0,
    image_scale: float = 1.0,
    translate: bool = True,
    n_static: int = 300,
    n_dynamic: int = 60,
    seed: int = 0,
):
    """Returns (tracks, cameras, depth, dynamic [K] bool)."""
    rng = np.random.default_rng(seed)
    static = np.stack(
        [rng.uniform(-4, 4, n_static), rng.uniform(-3, 3, n_static), rng.uniform(5, 12, n_static)],
        -1,
    )
    centre = np.array([0.0, 0.5, 6.0])
    cluster = centre + rng.normal(0, 0.4, (n_dynamic, 3))
    W, H = round(width * image_scale), round(height * image_scale)
    f = 280.0 * image_scale
    Kmat = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    Ks, Ts, xys, deps = [], [], [], []
    for t in range(n):
        R = _rot_y(0.01 * t)
        c = np.array([0.08 * t if translate else 0.0, 0.0, 0.0])  # camera centre in the world
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ c
        pts = np.concatenate([static, cluster + np.array([0.12, -0.05, 0.0]) * t], 0)
        cam = pts @ R.T + T[:3, 3]
        uv = cam[:, :2] / cam[:, 2:] * f + np.array([W / 2, H / 2])
        Ks.append(Kmat)
        Ts.append(T)
        xys.append(uv)
        deps.append(cam[:, 2])
    xy = np.stack(xys).astype(np.float32)
    z = np.stack(deps)
    m = image_scale  # margin, proportional to the image size
    visible = (
        (xy[..., 0] > m) & (xy[..., 0] < W - m) & (xy[..., 1] > m) & (xy[..., 1] < H - m) & (z > 0)
    )
    depth = np.zeros((n, H, W), np.float32)
    r = max(1, round(2 * image_scale))
    for t in range(n):
        order = np.argsort(-z[t])  # far first, near overwrite
        for i in order:
            if visible[t, i]:
                u, v = int(xy[t, i, 0]), int(xy[t, i, 1])
                depth[t, max(0, v - r) : v + r + 1, max(0, u - r) : u + r + 1] = z[t, i]
    T_all = np.stack(Ts)
    T_all[:, :3, 3] *= world_scale
    cams = Cameras(np.stack(Ks), T_all, W, H)
    dyn = np.zeros(len(xy[0]), bool)
    dyn[n_static:] = True
    return (
        Tracks(xy, visible),
        cams,
        Depth(depth * world_scale, (depth > 0).astype(np.float32)),
        dyn,
    )


@pytest.fixture
def scene():
    return make_scene
