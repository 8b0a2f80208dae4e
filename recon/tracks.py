"""Dense point tracks from chained optical flow (OpenCV DIS)."""

from __future__ import annotations

import numpy as np


def grid_points(width: int, height: int, nx: int, ny: int) -> np.ndarray:
    """A regular nx x ny grid of query points at pixel centres. Returns [ny * nx, 2] float32 (x, y).

    Point (i, j) sits at the centre of pixel (floor((i + 0.5) W / nx), floor((j + 0.5) H / ny)),
    i.e. at continuous coordinates ending in .5 (pixel centres at +0.5).
    """
    if nx < 1 or ny < 1 or nx > width or ny > height:
        raise ValueError(f"grid of {nx}x{ny} points does not fit a {width}x{height} image")
    u = np.floor((np.arange(nx) + 0.5) * width / nx) + 0.5
    v = np.floor((np.arange(ny) + 0.5) * height / ny) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float32)
