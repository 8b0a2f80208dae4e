"""Initial Gaussians from per-frame depth and cameras, on the static, confident pixels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from recon.projection import backproject, project
from splatting.gaussians import Gaussians, new_params


@dataclass
class InitConfig:
    stride: int = 4  # sample every stride-th pixel in x and y
    max_points: int = 60000
    min_confidence: float = 0.3  # depth confidence below this is not used
    static_threshold: float = 0.5  # pixels with static weight below this are not used
    opacity: float = 0.1
    staticness: float = 0.99
    scale_neighbours: int = (
        3  # initial scale = scale_factor x RMS distance to this many nearest points
    )
    scale_factor: float = 1.0
    sh_degree: int = 3


def off_mask(
    xyz: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, dynamic: np.ndarray
) -> np.ndarray:
    """[P] bool: the points that project onto no dynamic pixel of any view (``dynamic`` [V, H, W]).

    Sparse structure-from-motion points can sit on moving objects (a feature that moves slowly, or
    with the camera, triangulates within the error bounds). Such a point becomes a Gaussian that
    no loss can remove when the object covers it in every view, so a point seen through a dynamic
    pixel in any view is dropped; a static point dropped this way (occluded by a moving object in
    some view) costs nothing, as the depth initialisation covers its surface."""
    V, H, W = dynamic.shape
    keep = np.ones(len(xyz), bool)
    for v in range(V):
        _, _, _, u, w, inside = project(xyz, K[v], T_cam_world[v], W, H)
        hit = np.zeros(len(xyz), bool)
        hit[inside] = dynamic[v, w[inside], u[inside]]
        keep &= ~hit
    return keep


def init_from_depth(
    frames: np.ndarray,  # [V, H, W, 3] uint8
    depth: np.ndarray,  # [V, H, W] float, 0 = unknown
    confidence: np.ndarray,  # [V, H, W] in [0, 1]
    K: np.ndarray,  # [V, 3, 3]
    T_cam_world: np.ndarray,  # [V, 4, 4]
    static_weight: np.ndarray | None = None,  # [V, H, W], 1 = static
    cfg: InitConfig | None = None,
    *,
    seed: int = 0,
    extra_points: tuple[np.ndarray, np.ndarray] | None = None,  # (xyz [P, 3], rgb [P, 3] uint8)
) -> Gaussians:
    """Gaussians at back-projected static pixels (and optional sparse points), colours from the
    frames, isotropic scales from nearest-neighbour spacing. Returns float32 raw parameters on the
    CPU."""
    cfg = cfg or InitConfig()
    V, H, W = depth.shape
    if frames.shape[:3] != (V, H, W) or confidence.shape != (V, H, W):
        raise ValueError(
            f"init_from_depth: frames {frames.shape}, "
            f"depth {depth.shape}, confidence {confidence.shape} disagree"
        )
    rng = np.random.default_rng(seed)
    s = max(1, cfg.stride)
    usable = depth > 0
    if static_weight is not None:
        usable &= static_weight >= cfg.static_threshold
    # Confident pixels only, unless they are too few to seed the model (e.g. a camera that only
    # rotates has a far-shell depth with confidence 0): then every pixel with a depth.
    confident = usable & (confidence >= cfg.min_confidence)
    if confident[:, ::s, ::s].sum() < min(cfg.max_points, usable[:, ::s, ::s].sum()) // 4:
        confident = usable
    pts, cols = [], []
    gh, gw = (H + s - 1) // s, (W + s - 1) // s
    for v in range(V):
        # Coverage sampling: a frame adds points only in the stride cells that the points taken
        # so far do not already cover (consistent with this frame's depth), so overlapping views
        # do not stack layers of Gaussians on the same surface.
        covered = np.zeros((gh, gw), bool)
        if pts:
            pc, xn, yn, u, w, inside = project(np.concatenate(pts), K[v], T_cam_world[v], W, H)
            u, w, pc, xn, yn = u[inside], w[inside], pc[inside], xn[inside], yn[inside]
            # compare distances along the ray (robust to depth maps of differently oriented views)
            ray = np.sqrt(1 + xn * xn + yn * yn)
            d = depth[v, w, u] * ray
            seen = (d > 0) & (np.abs(np.linalg.norm(pc, axis=1) - d) < 0.1 * d)
            covered[w[seen] // s, u[seen] // s] = True
        vs, us = np.mgrid[0:H:s, 0:W:s]
        vs, us = vs.ravel(), us.ravel()
        keep = confident[v, vs, us] & ~covered[vs // s, us // s]
        vs, us = vs[keep], us[keep]
        if len(vs) == 0:
            continue
        pts.append(backproject(depth[v], K[v], T_cam_world[v], us, vs))
        cols.append(frames[v, vs, us])
    if extra_points is not None and len(extra_points[0]):
        pts.append(np.asarray(extra_points[0], np.float64))
        cols.append(np.asarray(extra_points[1], np.uint8))
    if not pts:
        raise ValueError(
            "init_from_depth: no pixel has usable depth (all unknown, low confidence or dynamic)"
        )
    xyz = np.concatenate(pts)
    rgb = np.concatenate(cols)
    if len(xyz) > cfg.max_points:
        keep = rng.choice(len(xyz), cfg.max_points, replace=False)
        xyz, rgb = xyz[keep], rgb[keep]
    k = min(cfg.scale_neighbours + 1, len(xyz))
    if k > 1:
        dist, _ = cKDTree(xyz).query(xyz, k=k)
        d = np.sqrt((dist[:, 1:] ** 2).mean(axis=1))
        d = np.clip(d, np.percentile(d, 1) + 1e-9, np.percentile(d, 99)) * cfg.scale_factor
    else:
        d = np.full(len(xyz), 0.01)
    means = torch.from_numpy(xyz.astype(np.float32))
    colors = torch.from_numpy(rgb.astype(np.float32) / 255.0)
    # The log is taken here, in numpy, not by torch's threaded CPU log: as a process's first op on
    # the worker threads it now and then came out wrong (common/threads.py), and the
    # starting model, and with it the training, then differed between runs.
    log_scales = torch.from_numpy(np.repeat(np.log(d)[:, None], 3, axis=1).astype(np.float32))
    return new_params(
        means,
        colors,
        log_scales,
        log_scales=True,
        opacity=cfg.opacity,
        staticness=cfg.staticness,
        sh_degree=cfg.sh_degree,
    )
