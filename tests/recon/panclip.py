"""A tiny pure-rotation clip for tests: views of a photograph at infinity (exact homographies),
optionally with a textured object pasted at a fixed place in the image (a subject the camera
follows)."""

from __future__ import annotations

import cv2
import numpy as np
import skimage.data
from scipy.spatial.transform import Rotation


def pan_clip(
    n: int = 10,
    width: int = 240,
    height: int = 136,
    focal: float = 220.0,
    deg_per_frame: tuple[float, float, float] = (1.5, 0.4, 0.2),  # yaw, pitch, roll
    subject_frac: float = 0.0,  # side of a followed subject, as a fraction of the image (0 = none)
):
    """Returns frames [N, H, W, 3] uint8, R_cam_world [N, 3, 3], K [3, 3], masks [N, H, W] bool."""
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    src = np.concatenate(
        [skimage.data.astronaut(), cv2.resize(skimage.data.coffee(), (512, 512))], 1
    )
    src = cv2.resize(src, (1600, 800), interpolation=cv2.INTER_AREA)
    Ks = np.array([[800.0, 0, 800], [0, 800, 400], [0, 0, 1]])
    Rs = np.stack(
        [
            Rotation.from_euler("yxz", np.multiply(deg_per_frame, i), degrees=True).as_matrix()
            for i in range(n)
        ]
    )
    # OpenCV warps in integer pixel coordinates; ours put pixel centres at +0.5
    shift = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    frames = np.stack(
        [
            cv2.warpPerspective(
                src,
                np.linalg.inv(shift) @ Ks @ R.T @ np.linalg.inv(K) @ shift,
                (width, height),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            )
            for R in Rs
        ]
    )
    masks = np.zeros((n, height, width), bool)
    if subject_frac > 0:
        tex = cv2.resize(
            skimage.data.chelsea(), (int(subject_frac * width), int(subject_frac * height))
        )
        y0, x0 = (height - tex.shape[0]) // 2, (width - tex.shape[1]) // 2
        frames[:, y0 : y0 + tex.shape[0], x0 : x0 + tex.shape[1]] = tex
        masks[:, y0 : y0 + tex.shape[0], x0 : x0 + tex.shape[1]] = True
    return frames, Rs, K, masks
