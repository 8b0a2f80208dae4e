"""The classical motion cue the mask benchmark compares against.

For each frame t: DIS optical flow t -> t-1 and t -> t+1 at a working width of 427 px, a RANSAC
homography fitted to each flow field, the residual flow (flow minus the homography's motion)
marked moving above 1.5 px, the pixelwise minimum over the two directions (a pixel is moving only
if it disagrees with the dominant motion towards both neighbours), then a 3x3 opening and a 5x5
closing. Masks come back at the input resolution.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from tqdm import tqdm


@dataclass
class BaselineConfig:
    width: int = 427  # working width in pixels
    threshold_px: float = 1.5  # residual flow marked moving, in working-resolution pixels
    ransac_px: float = 1.0  # RANSAC inlier threshold for the homography
    grid_step: int = 4  # flow samples used to fit the homography, every grid_step pixels
    open_size: int = 3
    close_size: int = 5


def _gray(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    return cv2.resize(g, size, interpolation=cv2.INTER_AREA)


def _dis() -> cv2.DISOpticalFlow:
    return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)


def homography_residual(
    flow: np.ndarray, *, ransac_px: float = 1.0, grid_step: int = 4
) -> np.ndarray:
    """flow [H, W, 2] -> |flow - homography flow| [H, W] for the RANSAC homography of the flow."""
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    src = np.stack([xs + 0.5, ys + 0.5], -1)  # pixel centres
    dst = src + flow
    s = src[::grid_step, ::grid_step].reshape(-1, 2)
    d = dst[::grid_step, ::grid_step].reshape(-1, 2)
    H, _ = cv2.findHomography(s, d, cv2.RANSAC, ransac_px, maxIters=2000, confidence=0.995)
    if H is None:
        return np.linalg.norm(flow, axis=-1)
    warped = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(h, w, 2)
    return np.linalg.norm(dst - warped, axis=-1)


def baseline_masks(
    frames: np.ndarray, cfg: BaselineConfig | None = None, *, progress: bool = True
) -> np.ndarray:
    """frames [N, H, W, 3] uint8 -> masks [N, H, W] bool (True = moving)."""
    cfg = cfg or BaselineConfig()
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"baseline_masks: frames must be [N, H, W, 3] uint8, got {frames.shape} {frames.dtype}"
        )
    n, H, W = frames.shape[:3]
    if n < 2:
        raise ValueError("baseline_masks needs at least 2 frames")
    k_open = np.ones((cfg.open_size, cfg.open_size), np.uint8)
    k_close = np.ones((cfg.close_size, cfg.close_size), np.uint8)
    out = np.zeros((n, H, W), bool)
    for t, res in enumerate(residual_maps(frames, cfg, progress=progress)):
        m = (res > cfg.threshold_px).astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k_open)
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k_close)
        out[t] = cv2.resize(m, (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
    return out


def residual_maps(
    frames: np.ndarray, cfg: BaselineConfig | None = None, *, progress: bool = False
) -> Iterator[np.ndarray]:
    """frames [N, H, W, 3] uint8 (N >= 2) -> for each frame, [h, w] float32: per pixel, the
    smaller of the residual flows (flow minus its homography's motion) towards the previous and
    the next frame, in pixels at the working size (w = min(cfg.width, W)); the first and last
    frames have one neighbour (a single frame gives zeros). One frame at a time, so that a long
    clip needs no more memory."""
    cfg = cfg or BaselineConfig()
    n, H, W = frames.shape[:3]
    w = min(cfg.width, W)
    size = (w, max(1, round(H * w / W)))
    dis = _dis()
    grays = {}
    for t in tqdm(range(n), desc="residual flow", disable=not progress, leave=False):
        for s in (t - 1, t, t + 1):
            if 0 <= s < n and s not in grays:
                grays[s] = _gray(frames[s], size)
        grays.pop(t - 2, None)
        res = None
        for s in (t - 1, t + 1):
            if 0 <= s < n:
                flow = dis.calc(grays[t], grays[s], None)
                r = homography_residual(flow, ransac_px=cfg.ransac_px, grid_step=cfg.grid_step)
                res = r if res is None else np.minimum(res, r)
        yield np.zeros(size[::-1], np.float32) if res is None else res.astype(np.float32)
