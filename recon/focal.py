"""Focal length (pixels) from two-view relations, with the principal point at the image centre.

- ``focal_from_fundamentals``: for the right focal length ``K^T F K`` is an essential matrix, whose
  two non-zero singular values are equal (Mendonca and Cipolla, CVPR 1999). Every pair votes with
  the focal length that minimises ``(s1 - s2) / (s1 + s2)``; the median vote is the estimate and
  the fraction of pairs agreeing with it says how much to trust it. Needs camera translation: pure
  rotations give no fundamental matrix, and nearly pure ones give noise.
- ``focal_from_homographies``: for a rotating camera ``K^-1 H K`` is a rotation; the focal length
  that makes it closest to one (over several homographies) is the estimate.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def _K(f: float, w: int, h: int) -> np.ndarray:
    return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])


def _grid_search(cost: Callable[[float], float], lo: float, hi: float, n: int = 60) -> float:
    grid = np.geomspace(lo, hi, n)
    costs = [cost(f) for f in grid]
    i = int(np.argmin(costs))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, n - 1)]
    for _ in range(30):  # golden-section refinement on the bracket
        m1, m2 = a + 0.382 * (b - a), a + 0.618 * (b - a)
        if cost(m1) < cost(m2):
            b = m2
        else:
            a = m1
    return 0.5 * (a + b)


def essential_cost(F: np.ndarray, f: float, w: int, h: int) -> float:
    """(s1 - s2) / (s1 + s2) of K^T F K: 0 when ``f`` makes F an essential matrix."""
    K = _K(f, w, h)
    s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
    return float((s[0] - s[1]) / max(s[0] + s[1], 1e-300))


def focal_from_fundamentals(
    Fs: list[np.ndarray],  # fundamental matrices [3, 3] (x2^T F x1 = 0, pixels)
    width: int,
    height: int,
    frange: tuple[float, float] = (0.3, 3.0),  # search range of f / max(W, H)
    agree: float = 0.2,  # a pair agrees when its own best focal is within 20% of the estimate
) -> tuple[float, float]:
    """Focal length in pixels that best turns the F matrices into essential matrices, and the
    fraction of pairs that agree with it. Each pair votes with its own best focal length on a
    log grid; the estimate is the median vote (a pair whose best value is the edge of the range
    carries no information and does not vote)."""
    if not Fs:
        raise ValueError("focal_from_fundamentals: no fundamental matrix given")
    s = max(width, height)
    grid = np.geomspace(frange[0] * s, frange[1] * s, 80)
    votes = []
    for F in Fs:
        i = int(np.argmin([essential_cost(F, f, width, height) for f in grid]))
        if 0 < i < len(grid) - 1:
            votes.append(grid[i])
    if not votes:
        return float("nan"), 0.0
    f = float(np.median(votes))
    agreement = float(
        np.mean(np.abs(np.log(np.array(votes) / f)) < np.log1p(agree)) * len(votes) / len(Fs)
    )
    return f, agreement


def _orthogonality_cost(Hs: list[np.ndarray], f: float, w: int, h: int) -> float:
    K = _K(f, w, h)
    Ki = np.linalg.inv(K)
    cost = 0.0
    for H in Hs:
        M = Ki @ H @ K
        d = np.linalg.det(M)
        if abs(d) < 1e-300:
            cost += 1.0
            continue
        M = M / np.cbrt(d)  # homographies are known up to a scale of either sign
        cost += float(np.sum((M.T @ M - np.eye(3)) ** 2))
    return cost


def focal_from_homographies(
    Hs: list[np.ndarray], width: int, height: int, frange: tuple[float, float] = (0.3, 3.0)
) -> float:
    """Focal length in pixels that makes every ``K^-1 H K`` closest to a rotation."""
    if not Hs:
        raise ValueError("focal_from_homographies: no homography given")
    s = max(width, height)
    return _grid_search(
        lambda f: _orthogonality_cost(Hs, f, width, height), frange[0] * s, frange[1] * s
    )
