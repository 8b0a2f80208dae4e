"""Growing dynamic masks before their pixels are kept out (flow and features bleed across edges)."""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np


def dilate_masks(
    masks: np.ndarray, px: int, shape: Literal["ellipse", "square"] = "ellipse"
) -> np.ndarray:
    """Masks [N, H, W] (or one [H, W]) grown by ``px`` pixels with a (2 px + 1)-wide disc or square;
    returns bool of the same shape (a copy; unchanged when ``px`` <= 0)."""
    m = np.asarray(masks, bool)
    if px <= 0:
        return m.copy()
    size = (2 * px + 1, 2 * px + 1)
    kernel = (
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, size)
        if shape == "ellipse"
        else np.ones(size, np.uint8)
    )
    if m.ndim == 2:
        return cv2.dilate(m.astype(np.uint8), kernel) > 0
    return np.stack([cv2.dilate(f.astype(np.uint8), kernel) > 0 for f in m]) if len(m) else m.copy()
