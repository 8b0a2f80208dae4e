"""Pinhole projection of world points into a view and back-projection of pixels with depth
(OpenCV axes; the centre of pixel (u, v) is at (u + 0.5, v + 0.5), as everywhere in the project)."""

from __future__ import annotations

import numpy as np


def backproject(
    depth: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, us: np.ndarray, vs: np.ndarray
) -> np.ndarray:
    """World points [M, 3] of pixels (us, vs) (integer indices, centres at +0.5) with depth
    [H, W]."""
    z = depth[vs, us].astype(np.float64)
    x = (us + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (vs + 0.5 - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], axis=1)
    T_world_cam = np.linalg.inv(T_cam_world)
    return pc @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def project(xyz: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, width: int, height: int):
    """World points [P, 3] into one view: (camera points [P, 3], normalised x, y [P], pixel
    indices u, v [P], inside [P] bool = in front of the camera and inside the image). Values of
    points that are not ``inside`` are meaningless."""
    pc = xyz @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    xn, yn = pc[:, 0] / zs, pc[:, 1] / zs
    u = np.floor(xn * K[0, 0] + K[0, 2]).astype(np.int64)
    v = np.floor(yn * K[1, 1] + K[1, 2]).astype(np.int64)
    inside = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return pc, xn, yn, u, v, inside
