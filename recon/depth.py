"""Dense per-frame depth and confidence from known cameras and optical flow.

For every frame ``i`` and each neighbour ``j = i +- o`` (o in ``cfg.offsets``), the flow i->j
gives a correspondence for every pixel; with the cameras known, the depth along the pixel's ray
follows by linear least squares (two equations, one unknown). Each estimate comes with

- its relative uncertainty ``sigma_px / (z |du'/dz|)``: how far the point moves in view j per unit
  of depth. It is infinite under pure rotation and large for tiny baselines or near the epipole,
- a forward-backward check of the flow pair (occlusions, unreliable flow),
- its reprojection residual: a static point's correspondence lies on its epipolar line; a moving
  one usually does not.

The views of a pixel are fused by an inverse-variance weighted mean over the views that agree
with each other (moving points and mismatches usually do not). Confidence falls with the fused
uncertainty and with disagreement. Pixels without a usable estimate are holes: their depth is 0,
or, with ``fill_holes``, interpolated from the surroundings (harmonically, in log depth) with
confidence 0. A frame whose geometry is unobservable (the camera only rotates, or barely moves)
gets a constant far depth with confidence 0 instead of noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from tqdm import tqdm

from recon.morphology import dilate_masks
from recon.tracks import (
    FlowConfig,
    check_frames,
    compose_flow,
    compute_flow,
    make_dis,
    structure_tensor,
)
from recon.types import Cameras, Depth


@dataclass
class DepthConfig:
    offsets: tuple[int, ...] = (1, 2, 4, 8)  # neighbour frames i +- o used for triangulation
    flow: FlowConfig = field(default_factory=FlowConfig)
    flow_sigma: float = 0.08  # flow error (px) along the epipolar line on well-textured pixels ...
    texture_sigma: float = 0.25  # ... plus this / sqrt(gradient energy along the epipolar line)
    max_rel_sigma: float = 0.1  # estimates less certain than this (relative) are not used
    conf_rel_sigma: float = 0.03  # fused uncertainty at which confidence drops to 1/2
    fb_abs: float = 1.0  # flow pair forward-backward tolerance (px): fb_abs + fb_rel |flow|
    fb_rel: float = 0.05
    epi_tol: float = 1.0  # max reprojection residual (px) of a correspondence
    agree_rel: float = 0.05  # views agree if their depths differ by less than this (+ 2 sigma)
    min_observable: float = (
        0.02  # a frame with fewer usable pixels than this fraction is unobservable
    )
    mask_margin: int = 4  # px by which given dynamic masks are grown (flow bleeds across edges)
    fill_holes: bool = True  # interpolate holes (confidence stays 0 there)
    # depth of unobservable frames when no frame of the clip is observable (a number in
    # cameras.info["far_depth"], e.g. the far shell of a rotation-only camera model, wins)
    far_depth: float = 100.0


def _check_inputs(frames: np.ndarray, cameras: Cameras, masks: np.ndarray | None) -> None:
    check_frames(frames, "estimate_depth: frames")
    n, h, w = frames.shape[:3]
    if len(cameras) != n:
        raise ValueError(f"estimate_depth: {n} frames but {len(cameras)} cameras")
    if (cameras.width, cameras.height) != (w, h):
        raise ValueError(
            f"estimate_depth: cameras are for {cameras.width}x{cameras.height} images "
            f"but frames are {w}x{h}; use cameras.scaled(width, height)"
        )
    if masks is not None and (masks.shape != (n, h, w)):
        raise ValueError(
            f"estimate_depth: masks must be [N, H, W] = {(n, h, w)}, got {masks.shape}"
        )


class _Flows:
    """Flows between frame pairs, computed on demand (far pairs start from composed near ones)."""

    def __init__(self, gray: list[np.ndarray], cfg: FlowConfig, given: dict | None) -> None:
        self.gray, self.cfg = gray, cfg
        self.given = given or {}
        self.cache: dict[tuple[int, int], np.ndarray] = {}
        self.dis = make_dis(cfg)

    def get(self, i: int, j: int) -> np.ndarray:
        if (i, j) in self.given:
            return self.given[(i, j)]
        if (i, j) not in self.cache:
            d = j - i
            half = d // 2 if abs(d) > 1 else 0
            if half:  # initialise from the two halves, so large motions are found
                init = compose_flow(self.get(i, i + half), self.get(i + half, j))
                self.cache[(i, j)] = compute_flow(self.gray[i], self.gray[j], self.cfg, init=init)
            else:
                self.cache[(i, j)] = compute_flow(self.gray[i], self.gray[j], dis=self.dis)
        return self.cache[(i, j)]

    def forget_before(self, frame: int) -> None:
        """Drop computed flows that involve a frame before ``frame``."""
        for key in [k for k in self.cache if min(k) < frame]:
            del self.cache[key]


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, nearest: bool = False) -> np.ndarray:
    """img sampled at array coordinates (x, y) of shape [H, W] (replicated border)."""
    mode = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(
        img, x.astype(np.float32), y.astype(np.float32), mode, borderMode=cv2.BORDER_REPLICATE
    )


def _triangulate(
    rays: np.ndarray, K_j: np.ndarray, T_ji: np.ndarray, xj: np.ndarray, yj: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Depth along the rays of frame i from correspondences (xj, yj) in frame j.

    rays: [3, H, W] with z = 1 (camera i); T_ji maps camera i to camera j; xj, yj: [H, W]
    continuous pixel coordinates in j. Returns z, reprojection residual (px), depth in camera j
    and the image motion per unit depth (gx, gy) in j, each [H, W] float32.
    """
    M = K_j @ T_ji[:3, :3]
    b = K_j @ T_ji[:3, 3]
    m = [[float(v) for v in row] for row in M]
    a = [m[r][0] * rays[0] + m[r][1] * rays[1] + m[r][2] for r in range(3)]  # K R r, [H, W] each
    bx, by, bz = (float(v) for v in b)
    c1, d1 = xj * a[2] - a[0], bx - xj * bz
    c2, d2 = yj * a[2] - a[1], by - yj * bz
    den = c1 * c1 + c2 * c2
    z = (c1 * d1 + c2 * d2) / np.maximum(den, 1e-12)
    zj = z * a[2] + bz
    safe = np.where(np.abs(zj) < 1e-9, 1e-9, zj)
    px, py = (z * a[0] + bx) / safe, (z * a[1] + by) / safe
    residual = np.hypot(px - xj, py - yj)
    # image motion per unit depth: d(u')/dz = (a_xy b_z - a_z b_xy) / zj^2
    gx, gy = (a[0] * bz - a[2] * bx) / (safe * safe), (a[1] * bz - a[2] * by) / (safe * safe)
    return z, residual, zj, gx, gy


def _harmonic_fill(value: np.ndarray, valid: np.ndarray, iters: int = 30) -> np.ndarray:
    """Fill ``value`` [H, W] where ``valid`` is False with a harmonic (Laplace) interpolant.

    Coarse-to-fine: each level starts from the upsampled coarser solution and relaxes the hole
    pixels towards the mean of their four neighbours, the known pixels held fixed.
    """
    if valid.all() or not valid.any():
        return value
    if min(value.shape) > 4:  # solve a half-size problem first, for a good start
        h, w = value.shape
        hh, hw = (h + 1) // 2, (w + 1) // 2
        wv = cv2.resize(valid.astype(np.float32), (hw, hh), interpolation=cv2.INTER_AREA)
        vv = cv2.resize(
            np.where(valid, value, 0).astype(np.float32), (hw, hh), interpolation=cv2.INTER_AREA
        )
        coarse_valid = wv > 0.99
        coarse = _harmonic_fill(
            np.where(coarse_valid, vv / np.maximum(wv, 1e-6), 0), coarse_valid, iters
        )
        start = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        start = np.full(value.shape, float(value[valid].mean()), np.float32)
    x = np.where(valid, value, start).astype(np.float32)
    hole = ~valid
    for _ in range(iters):
        p = np.pad(x, 1, mode="edge")
        avg = 0.25 * (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])
        x[hole] = avg[hole]
    return x


def fill_depth(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Depth [H, W] with the pixels where ``valid`` is False interpolated harmonically in log
    depth from the valid ones. Returns float32 [H, W] (unchanged if nothing or all is valid)."""
    if valid.all() or not valid.any():
        return depth.astype(np.float32)
    log_d = np.where(valid, np.log(np.maximum(depth, 1e-12)), 0).astype(np.float32)
    return np.where(valid, depth, np.exp(_harmonic_fill(log_d, valid))).astype(np.float32)


def _rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Per-pixel camera rays [3, H, W] float32 through pixel centres, scaled to z = 1."""
    gx, gy = np.meshgrid(
        np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5
    )
    Kinv = np.linalg.inv(K)
    rays = np.stack([Kinv[r, 0] * gx + Kinv[r, 1] * gy + Kinv[r, 2] for r in range(3)])
    return (rays / rays[2]).astype(np.float32)  # the ray parameter is then the depth


class _Frame:
    """Per-frame quantities shared by all of its views."""

    def __init__(self, gray: np.ndarray, K: np.ndarray) -> None:
        h, w = gray.shape
        self.gx, self.gy = np.meshgrid(
            np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)
        )
        self.rays = _rays(K, w, h)
        self.sxx, self.sxy, self.syy = structure_tensor(gray)


def _view(
    fr: _Frame,
    fwd: np.ndarray,
    bwd: np.ndarray,
    K_j: np.ndarray,
    T_ji: np.ndarray,
    mask_j: np.ndarray | None,
    cfg: DepthConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] from one neighbour view and its relative uncertainty [H, W] (inf = unusable)."""
    h, w = fwd.shape[:2]
    xj, yj = fr.gx + fwd[..., 0], fr.gy + fwd[..., 1]  # array coordinates in j
    back = _bilinear(bwd, xj, yj)
    fb = np.hypot(fwd[..., 0] + back[..., 0], fwd[..., 1] + back[..., 1])
    ok = fb < cfg.fb_abs + cfg.fb_rel * np.hypot(fwd[..., 0], fwd[..., 1])
    ok &= (xj > -0.5) & (xj < w - 0.5) & (yj > -0.5) & (yj < h - 0.5)
    if mask_j is not None:
        ok &= _bilinear(mask_j, xj, yj, nearest=True) == 0
    z, res, zj, dx, dy = _triangulate(fr.rays, K_j, T_ji, xj + 0.5, yj + 0.5)
    # flow error along the epipolar line grows where the image has little texture along it
    speed = np.maximum(np.hypot(dx, dy), 1e-12)
    ex, ey = dx / speed, dy / speed
    energy = ex * ex * fr.sxx + 2 * ex * ey * fr.sxy + ey * ey * fr.syy
    sigma_px = cfg.flow_sigma + cfg.texture_sigma / np.sqrt(np.maximum(energy, 1e-6))
    rel = sigma_px / np.maximum(np.abs(z) * speed, 1e-12)
    ok &= (z > 0) & (zj > 0) & (res < cfg.epi_tol) & (rel < cfg.max_rel_sigma)
    return np.where(ok, z, 0).astype(np.float32), np.where(ok, rel, np.inf).astype(np.float32)


def _fuse(
    views: list[tuple[np.ndarray, np.ndarray]], agree_rel: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-variance fusion over the views that agree with the weighted mean.

    Returns depth (0 = none), fused relative sigma (inf = none) and the agreeing weight fraction.
    """
    h, w = views[0][0].shape
    sum_w, sum_wz = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    for z, rel in views:
        wgt = 1.0 / np.maximum(rel, 1e-6) ** 2  # 0 where rel = inf
        sum_w += wgt
        sum_wz += wgt * z
    z0 = sum_wz / np.maximum(sum_w, 1e-20)
    in_w, in_wz = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    for z, rel in views:
        with np.errstate(invalid="ignore"):  # inf * 0 where a view has no estimate
            wgt = np.where(
                np.abs(z - z0) < (agree_rel + 2 * rel) * z0, 1.0 / np.maximum(rel, 1e-6) ** 2, 0
            )
        in_w += wgt
        in_wz += wgt * z
    usable = in_w > 0
    fused = np.where(usable, in_wz / np.maximum(in_w, 1e-20), 0).astype(np.float32)
    rel_fused = np.where(usable, 1.0 / np.sqrt(np.maximum(in_w, 1e-20)), np.inf).astype(np.float32)
    return fused, rel_fused, (in_w / np.maximum(sum_w, 1e-20)).astype(np.float32)


def _consistency(
    i: int,
    depth: np.ndarray,
    rel: np.ndarray,
    cameras: Cameras,
    offsets: tuple[int, ...],
    agree_rel: float,
) -> tuple[np.ndarray, np.ndarray]:
    """How many neighbour depth maps agree with frame i's depth where they can see its points.

    Returns (agreeing, checked) counts [H, W].
    """
    n, h, w = depth.shape
    agree = np.zeros((h, w), np.float32)
    checked = np.zeros((h, w), np.float32)
    X = _rays(cameras.K[i], w, h) * depth[i]
    for o in offsets:
        for j in (i - o, i + o):
            if not 0 <= j < n:
                continue
            T = cameras.T_cam_world[j] @ np.linalg.inv(cameras.T_cam_world[i])
            R, t = [[float(v) for v in row] for row in T[:3, :3]], [float(v) for v in T[:3, 3]]
            Xj = [R[r][0] * X[0] + R[r][1] * X[1] + R[r][2] * X[2] + t[r] for r in range(3)]
            K = cameras.K[j]
            zj = np.maximum(Xj[2], 1e-9)
            u = K[0, 0] * Xj[0] / zj + K[0, 1] * Xj[1] / zj + K[0, 2] - 0.5  # array coordinates
            v = K[1, 1] * Xj[1] / zj + K[1, 2] - 0.5
            dj = _bilinear(depth[j], u, v, nearest=True)
            rj = _bilinear(rel[j], u, v, nearest=True)
            seen = (
                (depth[i] > 0)
                & (Xj[2] > 0)
                & (u > -0.5)
                & (u < w - 0.5)
                & (v > -0.5)
                & (v < h - 0.5)
                & (dj > 0)
            )
            ok = seen & (np.abs(dj - zj) < (agree_rel + 2 * (rel[i] + rj)) * zj)
            checked += seen
            agree += ok
    return agree, checked


def estimate_depth(
    frames: np.ndarray,
    cameras: Cameras,
    cfg: DepthConfig | None = None,
    *,
    flows: dict[tuple[int, int], np.ndarray] | None = None,
    masks: np.ndarray | None = None,
    progress: bool = False,
) -> Depth:
    """Dense depth [N, H, W] and confidence [N, H, W] for every frame.

    frames: [N, H, W, 3] uint8; cameras: N cameras for images of that size. flows: optional
    cache {(i, j): flow i->j [H, W, 2]} (e.g. filled by compute_tracks) used where it has the
    pair; other flows are computed (and not added to it). masks: optional [N, H, W] bool,
    True = dynamic; such pixels (grown by ``cfg.mask_margin``) get no depth of their own (they
    are filled like holes) and are not used as correspondences.
    """
    cfg = cfg or DepthConfig()
    _check_inputs(frames, cameras, masks)
    if not cfg.offsets or min(cfg.offsets) < 1:
        raise ValueError(f"DepthConfig.offsets must be positive frame offsets, got {cfg.offsets}")
    n, h, w = frames.shape[:3]
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    grown = None
    if masks is not None:
        grown = dilate_masks(masks, cfg.mask_margin).astype(np.uint8)
    flow_src = _Flows(gray, cfg.flow, flows)
    depth = np.zeros((n, h, w), np.float32)
    rel = np.full((n, h, w), np.inf, np.float32)
    agreement = np.zeros((n, h, w), np.float32)
    T = cameras.T_cam_world
    for i in tqdm(range(n), desc="depth", disable=not progress, leave=False):
        fr = _Frame(gray[i], cameras.K[i])
        views = []
        for o in cfg.offsets:
            for j in (i - o, i + o):
                if 0 <= j < n:
                    mask_j = None if grown is None else grown[j]
                    views.append(
                        _view(
                            fr,
                            flow_src.get(i, j),
                            flow_src.get(j, i),
                            cameras.K[j],
                            T[j] @ np.linalg.inv(T[i]),
                            mask_j,
                            cfg,
                        )
                    )
        if views:
            depth[i], rel[i], agreement[i] = _fuse(views, cfg.agree_rel)
        if grown is not None:
            depth[i][grown[i] > 0], rel[i][grown[i] > 0] = 0, np.inf
        flow_src.forget_before(i + 1 - max(cfg.offsets))
    conf = np.zeros((n, h, w), np.float32)
    for i in range(n):
        # a point must agree with most neighbour depth maps that see it (moving things and
        # mismatches rarely do)
        agree, checked = _consistency(i, depth, rel, cameras, cfg.offsets, cfg.agree_rel)
        ratio = np.where(checked > 0, agree / np.maximum(checked, 1), 0.5)
        keep = (depth[i] > 0) & (ratio >= 0.5)
        conf[i] = np.where(
            keep, agreement[i] * ratio / (1.0 + (rel[i] / cfg.conf_rel_sigma) ** 2), 0
        )
    depth[conf <= 0] = 0
    observable = (conf > 0).mean(axis=(1, 2)) >= cfg.min_observable
    hint = cameras.info.get("far_depth") if isinstance(cameras.info, dict) else None
    far = float(hint) if isinstance(hint, (int, float)) and hint > 0 else cfg.far_depth
    _finish(depth, conf, observable, far, cfg.fill_holes)
    return Depth(depth, conf)


def _finish(
    depth: np.ndarray, conf: np.ndarray, observable: np.ndarray, far_default: float, fill: bool
) -> None:
    """Fill holes (or leave them 0) and give unobservable frames a constant far depth: the 95th
    percentile of the observable frames' depths, or ``far_default`` if no frame is observable."""
    seen = depth[observable]
    far = (
        float(np.percentile(seen[seen > 0], 95)) if seen.size and (seen > 0).any() else far_default
    )
    for i in range(len(depth)):
        if not observable[i]:
            depth[i] = far
            conf[i] = 0
        elif fill:
            depth[i] = fill_depth(depth[i], conf[i] > 0)
