"""Pose utilities shared by the camera paths: candidate models, gaps and gauge.

model = Model(K, T, registered, points)       # what a mapping path produces
T = interpolate_poses(model.T, model.registered)
T, points, scale = normalize_gauge(T, points)  # world = first camera, median depth 1
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from recon.types import SparsePoints


@dataclass
class Model:
    """A candidate reconstruction: poses for some frames, shared-or-per-frame K, points."""

    K: np.ndarray  # [N, 3, 3]
    T: np.ndarray  # [N, 4, 4] (identity where not registered)
    registered: np.ndarray  # [N] bool
    points: SparsePoints
    k1: float = 0.0
    reproj_px: float = float("nan")
    notes: dict[str, Any] = field(default_factory=dict)  # path-specific figures for the report


def interpolate_poses(T: np.ndarray, registered: np.ndarray) -> np.ndarray:  # [N, 4, 4]
    """Fill unregistered frames: slerp rotations and lerp camera centres between registered
    neighbours, hold the nearest registered pose at the ends."""
    idx = np.flatnonzero(registered)
    if len(idx) == 0:
        raise ValueError("interpolate_poses: no registered frame")
    out = T.copy()
    if len(idx) == len(T):
        return out
    R = T[idx, :3, :3]
    C = -np.einsum("nji,nj->ni", R, T[idx, :3, 3])  # centres
    missing = np.flatnonzero(~registered)
    if len(idx) == 1:
        out[missing] = T[idx[0]]
        return out
    slerp = Slerp(idx, Rotation.from_matrix(R))
    tq = np.clip(missing, idx[0], idx[-1])
    Rm = slerp(tq).as_matrix()
    Cm = np.stack([np.interp(tq, idx, C[:, k]) for k in range(3)], 1)
    out[missing, :3, :3] = Rm
    out[missing, :3, 3] = -np.einsum("nij,nj->ni", Rm, Cm)
    out[missing, 3] = [0, 0, 0, 1]
    return out


def normalize_gauge(
    T: np.ndarray, points: SparsePoints, rescale: bool = True
) -> tuple[np.ndarray, SparsePoints, float]:
    """World = first camera; scale (when ``rescale``) so that the median depth of the points
    (over the cameras) is 1."""
    T0_inv = np.linalg.inv(T[0])
    T_new = T @ T0_inv
    xyz = points.xyz @ T[0, :3, :3].T + T[0, :3, 3]
    scale = 1.0
    if rescale and len(xyz):
        z = np.concatenate(
            [xyz @ Ti[:3, :3].T[:, 2] + Ti[2, 3] for Ti in T_new[:: max(1, len(T) // 10)]]
        )
        z = z[z > 0]
        if z.size:
            scale = 1.0 / float(np.median(z))
    T_new[:, :3, 3] *= scale
    pts = SparsePoints(
        xyz * scale, points.rgb, points.error, points.obs_frame, points.obs_point, points.obs_xy
    )
    return T_new, pts, scale
