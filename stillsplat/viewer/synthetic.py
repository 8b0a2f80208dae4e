"""A small synthetic output folder in the layout of ``reconstruct.py``, for viewer tests and docs.

The scene (OpenCV-like axes, y down): a photo-textured back wall, a checkered floor, a static
ball, and a "moving" figure whose Gaussians have low staticness. The frames are point-splat
drawings of the scene with the figure at a different place in each frame; masks mark the
figure's pixels; renders are the frames without the figure. No pipeline stage runs here, and
``metrics.json`` holds only facts about this synthetic folder.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from common.atomic import atomic_save_npz, atomic_write_image, atomic_write_json, atomic_write_text
from recon.types import Cameras
from splatting.gaussians import logit, new_params, save_ply


def _plane(rng: np.random.Generator, n: int, origin, u, v) -> tuple[np.ndarray, np.ndarray]:
    """n points on origin + a*u + b*v, (a, b) uniform in [0, 1]^2; returns points [n, 3], ab
    [n, 2]."""
    ab = rng.uniform(size=(n, 2))
    pts = np.asarray(origin) + ab[:, :1] * np.asarray(u) + ab[:, 1:] * np.asarray(v)
    return pts, ab


def _ellipsoid(rng: np.random.Generator, n: int, center, radii) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(center) + d * np.asarray(radii)


def synthetic_scene(
    n_gaussians: int = 12_000, seed: int = 0
) -> tuple[dict[str, torch.Tensor], np.ndarray]:
    """Gaussian parameters of the synthetic scene and its dynamic flags [N] bool."""
    from skimage import data as skdata

    rng = np.random.default_rng(seed)
    n_wall, n_floor, n_ball = (
        int(0.5 * n_gaussians),
        int(0.25 * n_gaussians),
        int(0.125 * n_gaussians),
    )
    n_fig = n_gaussians - n_wall - n_floor - n_ball
    photo = skdata.astronaut()  # [512, 512, 3] uint8, ships with scikit-image

    wall, ab = _plane(rng, n_wall, (-3.0, -2.0, 2.0), (6.0, 0.0, 0.0), (0.0, 3.5, 0.0))
    px = np.clip((ab * [photo.shape[1] - 1, photo.shape[0] - 1]).astype(int), 0, 511)
    wall_rgb = photo[px[:, 1], px[:, 0]] / 255.0
    floor, ab = _plane(rng, n_floor, (-3.0, 1.5, -1.0), (6.0, 0.0, 0.0), (0.0, 0.0, 3.0))
    checker = (np.floor(ab[:, 0] * 8) + np.floor(ab[:, 1] * 4)) % 2
    floor_rgb = np.where(checker[:, None] > 0, [0.85, 0.85, 0.8], [0.25, 0.3, 0.35])
    ball = _ellipsoid(rng, n_ball, (1.3, 0.9, 0.6), (0.6, 0.6, 0.6))
    ball_rgb = np.tile([0.95, 0.55, 0.1], (n_ball, 1)) * rng.uniform(0.8, 1.0, size=(n_ball, 1))
    fig = _ellipsoid(rng, n_fig, (-0.9, 0.55, 0.4), (0.3, 0.95, 0.3))
    fig_rgb = np.tile([0.2, 0.45, 0.9], (n_fig, 1)) * rng.uniform(0.7, 1.0, size=(n_fig, 1))

    means = np.concatenate([wall, floor, ball, fig])
    rgb = np.concatenate([wall_rgb, floor_rgb, ball_rgb, fig_rgb])
    # sizes shrink with the count so that the surfaces stay covered about equally (and overdraw
    # stays realistic) at any n_gaussians
    size = math.sqrt(12_000 / n_gaussians)
    scales = size * np.concatenate(
        [
            np.tile(
                [0.06, 0.06, 0.01], (n_wall, 1)
            ),  # wall Gaussians lie in the wall plane (normal z)
            np.tile([0.07, 0.01, 0.07], (n_floor, 1)),  # floor: normal y
            np.full((n_ball + n_fig, 3), 0.05),
        ]
    )
    dynamic = np.zeros(len(means), bool)
    dynamic[-n_fig:] = True
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    params = new_params(t(means), t(rgb), t(scales), opacity=0.8)
    params["staticness"] = t(np.where(dynamic, logit(0.05).item(), logit(0.98).item()))
    return params, dynamic


def look_at_cameras(n: int, width: int, height: int) -> Cameras:
    """n cameras on an arc at z = -4.5 looking at the scene, OpenCV axes (y down)."""
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    T = []
    for ang in np.linspace(-0.35, 0.35, n):
        center = np.array([4.5 * math.sin(ang), -0.4, 0.4 - 4.5 * math.cos(ang)])
        z = np.array([0.0, 0.2, 0.6]) - center
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)  # world down (+y) x forward = right
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R_world_cam = np.stack([x, y, z], axis=1)
        T_world_cam = np.eye(4)
        T_world_cam[:3, :3], T_world_cam[:3, 3] = R_world_cam, center
        T.append(np.linalg.inv(T_world_cam))
    return Cameras(
        np.repeat(K[None], n, 0), np.stack(T), width, height, [f"{i:05d}.jpg" for i in range(n)]
    )


def _draw(
    cameras: Cameras,
    i: int,
    means: np.ndarray,
    rgb: np.ndarray,
    radius: np.ndarray,
    tag: np.ndarray,
):
    """Painter's-algorithm point splats: image [H, W, 3] uint8 and tag image [H, W] bool."""
    import cv2

    cam = (cameras.T_cam_world[i, :3, :3] @ means.T).T + cameras.T_cam_world[i, :3, 3]
    z = cam[:, 2]
    uv = (cameras.K[i] @ cam.T).T
    uv = uv[:, :2] / np.maximum(z[:, None], 1e-6) - 0.5  # continuous coords -> OpenCV pixel index
    img = np.full((cameras.height, cameras.width, 3), 255, np.uint8)
    tags = np.zeros((cameras.height, cameras.width), np.uint8)
    order = [j for j in np.argsort(-z) if z[j] > 0.1]  # far to near
    r = (
        np.maximum(1, np.round(cameras.K[i, 0, 0] * radius / np.maximum(z, 1e-6)))
        .astype(int)
        .tolist()
    )
    centers = np.round(uv).astype(int).tolist()
    colors = (rgb * 255).astype(np.uint8).tolist()
    for j in order:
        c = tuple(centers[j])
        cv2.circle(img, c, r[j], colors[j], -1)
        cv2.circle(tags, c, r[j], 255 if tag[j] else 0, -1)
    return img, tags > 0


def write_synthetic_out(
    out: str | Path,
    *,
    n_gaussians: int = 12_000,
    n_cameras: int = 5,
    width: int = 192,
    height: int = 144,
    seed: int = 0,
) -> Path:
    """Write a synthetic OUT folder (gaussians.ply, cameras.json, colmap points, frames, masks,
    masks_coarse, renders, depth.npz, config.yaml, metrics.json) with the project's writers."""
    import cv2

    t0 = time.process_time()
    out = Path(out)
    params, dynamic = synthetic_scene(n_gaussians, seed)
    save_ply(params, out / "gaussians.ply")
    cameras = look_at_cameras(n_cameras, width, height)
    cameras.save(out / "cameras.json")

    means = params["means"].numpy().astype(np.float64)
    rgb = np.clip(params["sh0"][:, 0].numpy() * 0.28209479177387814 + 0.5, 0, 1)
    radius = np.exp(params["scales"].numpy()).max(axis=1) * 1.2
    static = ~dynamic
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
    ]
    for k, j in enumerate(np.flatnonzero(static)[::10]):
        r, g, b = (rgb[j] * 255).astype(int)
        lines.append(
            f"{k + 1} {means[j, 0]:.6f} {means[j, 1]:.6f} {means[j, 2]:.6f} "
            f"{r} {g} {b} 0.5 1 {k} 2 {k}"
        )
    atomic_write_text(out / "colmap" / "sparse" / "0" / "points3D.txt", "\n".join(lines) + "\n")

    mask_fraction = []
    depth = np.zeros((n_cameras, height, width), np.float32)
    for i in range(n_cameras):
        moved = means.copy()
        moved[dynamic, 0] += 0.35 * (i - (n_cameras - 1) / 2)  # the figure walks along x
        frame, mask = _draw(cameras, i, moved, rgb, radius, dynamic)
        render, _ = _draw(cameras, i, means[static], rgb[static], radius[static], dynamic[static])
        coarse = cv2.GaussianBlur(mask.astype(np.float32), (9, 9), 3.0)
        atomic_write_image(out / "frames" / f"{i:05d}.jpg", frame)
        atomic_write_image(out / "renders" / f"{i:05d}.png", render)
        atomic_write_image(out / "masks" / f"{i:05d}.png", mask)
        atomic_write_image(
            out / "masks_coarse" / f"{i:05d}.png", (coarse * 255).round().astype(np.uint8)
        )
        mask_fraction.append(float(mask.mean()))
    atomic_save_npz(out / "depth.npz", depth=depth, confidence=np.zeros_like(depth))
    atomic_write_text(out / "config.yaml", f"# synthetic viewer scene, seed {seed}\n")
    atomic_write_json(
        out / "metrics.json",
        {
            "scene": "synthetic",
            "note": "synthetic folder written for the viewer; no pipeline stage ran",
            "gaussians": int(len(means)),
            "dynamic_gaussians": int(dynamic.sum()),
            "frames": n_cameras,
            "mean_dynamic_mask_fraction": float(np.mean(mask_fraction)),
            "write_cpu_s": time.process_time() - t0,
        },
    )
    return out
