"""Checks that camera poses explain the *static* scene, not a moving object.

A structure-from-motion run can "succeed" (every frame registered, sub-pixel reprojection error)
by reconstructing a large moving object that the camera follows (DAVIS motocross-jump: the bike).
The registration count cannot tell; the background can. For a static scene point seen at pixel
``x_a`` in frame a, its position in frame b must lie on the *positive-depth* part of the epipolar
line: the segment from the point at infinity ``K_b R_ab K_a^-1 x_a`` (depth -> inf) towards the
epipole (depth -> the nearest plausible depth). For a rotating camera that segment shrinks to the
point given by the infinite homography, so one residual covers both pans and translations.

``static_consistency`` measures, with dense optical flow between frame pairs, the fraction of
reliable pixels whose flow lands within ``tol_px`` of that segment. Pixels are the static ones when
masks are known; otherwise a band along the image border, where the static scene almost always is
(a followed subject sits inside the frame, not along all four edges).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FlowMatchConfig:
    step: int = 4  # sample every step-th pixel
    fb_max_px: float = 1.0  # forward-backward consistency limit
    min_eig: float = 2e-4  # minimum structure-tensor eigenvalue (gray in [0, 1], 5x5 window)
    preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM


def dis_flow(
    a: np.ndarray, b: np.ndarray, preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM
) -> np.ndarray:
    """Dense flow from RGB/gray uint8 image a to b (DIS).  [H, W, 2] float32, x' = x + flow."""
    ga = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.ndim == 3 else a
    gb = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY) if b.ndim == 3 else b
    dis = cv2.DISOpticalFlow_create(preset)
    return dis.calc(ga, gb, None)


def flow_matches(
    a: np.ndarray,  # [H, W, 3] uint8
    b: np.ndarray,  # [H, W, 3] uint8
    cfg: FlowMatchConfig = FlowMatchConfig(),
    keep: np.ndarray | None = None,  # [H, W] bool: pixels of a to consider (e.g. static)
) -> tuple[np.ndarray, np.ndarray]:
    """Reliable point matches a -> b from dense flow: forward-backward consistent, textured.

    Returns ``(xa [M, 2], xb [M, 2])`` float64 in continuous pixel coordinates (centre at +0.5).
    """
    h, w = a.shape[:2]
    fw = dis_flow(a, b, cfg.preset)
    bw = dis_flow(b, a, cfg.preset)
    ys, xs = np.mgrid[cfg.step // 2 : h : cfg.step, cfg.step // 2 : w : cfg.step]
    ys, xs = ys.ravel(), xs.ravel()
    f = fw[ys, xs].astype(np.float64)
    xb = np.stack([xs + f[:, 0], ys + f[:, 1]], 1)
    inside = (xb[:, 0] >= 0) & (xb[:, 0] <= w - 1) & (xb[:, 1] >= 0) & (xb[:, 1] <= h - 1)
    back = cv2.remap(
        bw,
        xb[:, 0].astype(np.float32).reshape(-1, 1),
        xb[:, 1].astype(np.float32).reshape(-1, 1),
        cv2.INTER_LINEAR,
    )
    fb = np.linalg.norm(f + back.reshape(-1, 2), axis=1)
    gray = (
        cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        if a.ndim == 3
        else a.astype(np.float32) / 255.0
    )
    eig = cv2.cornerMinEigenVal(gray, 5)[ys, xs]
    ok = inside & (fb < cfg.fb_max_px) & (eig > cfg.min_eig)
    if keep is not None:
        ok &= keep[ys, xs]
    xa = np.stack([xs, ys], 1).astype(np.float64)[ok] + 0.5
    return xa, xb[ok] + 0.5


def static_residual(
    xa: np.ndarray,  # [M, 2] pixels in frame a
    xb: np.ndarray,  # [M, 2] matching pixels in frame b
    K_a: np.ndarray,  # [3, 3]
    K_b: np.ndarray,  # [3, 3]
    T_a: np.ndarray,  # [4, 4] T_cam_world of frame a
    T_b: np.ndarray,  # [4, 4] T_cam_world of frame b
    min_depth: float,  # nearest plausible scene depth in frame a (same units as the translations)
) -> np.ndarray:  # [M] pixels; inf where no positive depth projects into b
    """Distance from ``xb`` to the image in b of the ray of ``xa`` for depths in
    [min_depth, inf)."""
    T_ab = T_b @ np.linalg.inv(T_a)
    R, t = T_ab[:3, :3], T_ab[:3, 3]
    rays = np.linalg.solve(K_a, np.c_[xa, np.ones(len(xa))].T).T  # [M, 3], z = 1
    inf_pt = rays @ R.T  # camera-b coordinates of the point at infinity (direction)
    w_max = 1.0 / max(min_depth, 1e-12)
    # X_b(w) ~ R ray + t w for inverse depth w in [0, w_max]; keep the part in front of camera b
    z0, tz = inf_pt[:, 2], t[2]
    eps = 1e-9
    lo = np.zeros(len(xa))
    hi = np.full(len(xa), w_max)
    if tz < 0:
        hi = np.minimum(hi, (z0 - eps) / -tz)
    elif tz > 0:
        lo = np.maximum(lo, (eps - z0) / tz)
    valid = (hi > lo) & ((z0 > eps) | (tz > 0))
    res = np.full(len(xa), np.inf)
    if not valid.any():
        return res
    P0 = inf_pt[valid] + np.outer(lo[valid], t)
    P1 = inf_pt[valid] + np.outer(hi[valid], t)
    p0 = (P0 @ K_b.T)[:, :2] / (P0 @ K_b.T)[:, 2:3]
    p1 = (P1 @ K_b.T)[:, :2] / (P1 @ K_b.T)[:, 2:3]
    seg = p1 - p0
    q = xb[valid] - p0
    s = np.clip(
        np.einsum("ij,ij->i", q, seg) / np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-18), 0.0, 1.0
    )
    res[valid] = np.linalg.norm(q - s[:, None] * seg, axis=1)
    return res


def border_band(height: int, width: int, frac: float) -> np.ndarray:  # [H, W] bool
    """Pixels within ``frac`` of the image size from any edge."""
    band = np.zeros((height, width), bool)
    bh, bw = max(1, int(round(frac * height))), max(1, int(round(frac * width)))
    band[:bh] = band[-bh:] = True
    band[:, :bw] = band[:, -bw:] = True
    return band


def camera_motion_px(
    frames: np.ndarray, masks: np.ndarray | None = None, border_frac: float = 0.2
) -> float:
    """Median image motion (pixels) of the static pixels (masks known) or of the image border,
    between the first frame and the next, a quarter-way, middle and last frames (the largest).

    A pair whose flow finds no reliable match has moved too far to be matched directly; when no
    pair matches at all the motion counts as the image diagonal, never as a still camera."""
    n, h, w = frames.shape[:3]
    keep = border_band(h, w, border_frac) if masks is None else ~masks[0]
    motion = []
    for b in sorted({1, n // 4, n // 2, n - 1} - {0}):
        if b >= n:
            continue
        xa, xb = flow_matches(frames[0], frames[b], keep=keep)
        if len(xa):
            motion.append(float(np.median(np.linalg.norm(xb - xa, axis=1))))
    if not motion:
        return 0.0 if n < 2 else float(np.hypot(h, w))
    return max(motion)


@dataclass(frozen=True)
class StaticCheckConfig:
    tol_px: float = 2.0  # a pixel is explained when its flow lands this close to the static segment
    n_pairs: int = 8  # frame pairs evaluated, spread over the clip
    max_gap: int = 5  # frames between the two frames of a pair (shorter clips use less)
    border_frac: float = 0.2  # width of the border band used when no masks are known
    min_depth_quantile: float = (
        0.02  # nearest plausible depth: this quantile of the sparse depths ...
    )
    min_depth_factor: float = 0.5  # ... times this factor
    flow: FlowMatchConfig = FlowMatchConfig()


def pair_schedule(n: int, n_pairs: int, max_gap: int) -> list[tuple[int, int]]:
    """Up to ``n_pairs`` (a, a + gap) pairs spread evenly over ``n`` frames."""
    gap = int(max(1, min(max_gap, (n - 1) // 3 if n > 3 else 1)))
    starts = np.unique(np.linspace(0, n - 1 - gap, min(n_pairs, n - gap)).round().astype(int))
    return [(int(a), int(a) + gap) for a in starts]


def min_scene_depth(cameras_T: np.ndarray, xyz: np.ndarray, cfg: StaticCheckConfig) -> float:
    """A lower bound for static depths from sparse points ([N, 4, 4] poses, [P, 3] points)."""
    if len(xyz) == 0:
        return 1e-3 * _baseline_scale(cameras_T)
    depths = []
    for T in cameras_T[:: max(1, len(cameras_T) // 10)]:
        z = xyz @ T[:3, :3].T[:, 2] + T[2, 3]
        depths.append(z[z > 0])
    d = np.concatenate(depths) if depths else np.zeros(0)
    if d.size == 0:
        return 1e-3 * _baseline_scale(cameras_T)
    return float(np.quantile(d, cfg.min_depth_quantile) * cfg.min_depth_factor)


def _baseline_scale(T: np.ndarray) -> float:
    centres = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    return float(max(np.linalg.norm(centres - centres.mean(0), axis=1).max(), 1e-6))


def static_consistency(
    frames: np.ndarray,  # [N, H, W, 3] uint8
    K: np.ndarray,  # [N, 3, 3]
    T_cam_world: np.ndarray,  # [N, 4, 4]
    *,
    min_depth: float,
    masks: np.ndarray | None = None,  # [N, H, W] bool, True = dynamic
    valid: np.ndarray | None = None,  # [N] bool: frames whose pose is estimated (others skipped)
    cfg: StaticCheckConfig = StaticCheckConfig(),
) -> dict:
    """Fraction of reliable static (or border) pixels whose motion the poses explain.

    Returns ``{"frac": float, "region": "static"|"border", "pixels": int,
    "pairs": [[a, b, frac], ...]}``; ``frac`` is nan when no pixel could be evaluated (textureless
    or no valid pairs).
    """
    n, h, w = frames.shape[:3]
    if K.shape != (n, 3, 3) or T_cam_world.shape != (n, 4, 4):
        raise ValueError(f"static_consistency: K {K.shape}, T {T_cam_world.shape} for {n} frames")
    region = "static" if masks is not None else "border"
    keep_all = border_band(h, w, cfg.border_frac) if masks is None else None
    ok_total = n_total = 0
    pairs = []
    for a, b in pair_schedule(n, cfg.n_pairs, cfg.max_gap):
        if valid is not None and not (valid[a] and valid[b]):
            continue
        keep = ~masks[a] if masks is not None else keep_all
        xa, xb = flow_matches(frames[a], frames[b], cfg.flow, keep)
        if masks is not None and len(xb):
            # the matched pixel in b must be static too
            ib = np.clip(xb.astype(int), 0, [w - 1, h - 1])
            sel = ~masks[b][ib[:, 1], ib[:, 0]]
            xa, xb = xa[sel], xb[sel]
        if len(xa) == 0:
            continue
        r = static_residual(xa, xb, K[a], K[b], T_cam_world[a], T_cam_world[b], min_depth)
        good = int((r < cfg.tol_px).sum())
        ok_total += good
        n_total += len(r)
        pairs.append([a, b, good / len(r)])
    frac = ok_total / n_total if n_total else float("nan")
    return {"frac": frac, "region": region, "pixels": n_total, "pairs": pairs}


def sampson_distance(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Sampson distance (pixels) of the matches xa -> xb [M, 2] to the fundamental matrix F."""
    a = np.c_[xa, np.ones(len(xa))]
    b = np.c_[xb, np.ones(len(xb))]
    Fa, Ftb = a @ F.T, b @ F
    num = np.einsum("ij,ij->i", b, Fa) ** 2
    return np.sqrt(
        num / np.maximum(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2, 1e-18)
    )


def track_support(
    xy: np.ndarray,  # [N, K, 2] track positions (NaN where absent)
    visible: np.ndarray,  # [N, K] bool
    K: np.ndarray,  # [N, 3, 3]
    T_cam_world: np.ndarray,  # [N, 4, 4]
    *,
    min_depth: float,
    tol_px: float = 1.0,
    n_pairs: int = 8,
    max_gap: int = 6,
    seed: int = 0,
) -> dict:
    """How much of the tracked motion the poses explain, against what a rigid two-view model does.

    For frame pairs spread over the clip, the share of the tracks seen in both frames (moving ones
    included) that lie within ``tol_px`` of their static segment under the poses
    (:func:`static_residual`), and the share within ``tol_px`` (Sampson distance) of the
    fundamental matrix fitted to the same tracks (RANSAC). The second is (up to RANSAC) an upper
    bound for any poses. A clearly lower first share means motion that a rigid two-view model
    explains and the poses do not: most often static structure with parallax (wrong translations
    or focal length, or a rotation-only model of a moving camera), which the segmentation then
    tends to take for moving; but when the camera barely translates, the fitted matrix can also
    absorb a moving object.

    Returns ``{"cameras": float, "fundamental": float,
    "pairs": [[a, b, cameras, fundamental], ...]}`` (shares None when no pair has enough tracks).
    """
    n = len(xy)
    pairs = []
    ok_cam = ok_fund = total = 0
    for a, b in pair_schedule(n, n_pairs, max_gap) if n >= 2 else []:
        both = visible[a] & visible[b]
        if both.sum() < 16:
            continue
        xa, xb = xy[a, both].astype(np.float64), xy[b, both].astype(np.float64)
        cv2.setRNGSeed(seed)
        F, _ = cv2.findFundamentalMat(xa, xb, cv2.FM_RANSAC, tol_px, 0.999)
        if F is None or F.shape[0] < 3:
            continue
        fund = int((sampson_distance(F[:3], xa, xb) < tol_px).sum())
        cam = int(
            (
                static_residual(xa, xb, K[a], K[b], T_cam_world[a], T_cam_world[b], min_depth)
                < tol_px
            ).sum()
        )
        ok_cam += cam
        ok_fund += fund
        total += len(xa)
        pairs.append([a, b, round(cam / len(xa), 3), round(fund / len(xa), 3)])
    if not total:
        return {"cameras": None, "fundamental": None, "pairs": pairs}
    return {
        "cameras": round(ok_cam / total, 3),
        "fundamental": round(ok_fund / total, 3),
        "pairs": pairs,
    }


def track_support_of(
    xy: np.ndarray,  # [N, K, 2]
    visible: np.ndarray,  # [N, K] bool
    K: np.ndarray,  # [N, 3, 3]
    T_cam_world: np.ndarray,  # [N, 4, 4]
    points: np.ndarray,  # [P, 3] the cameras' scene points (non-finite rows ignored)
    **kw,
) -> dict:
    """:func:`track_support` with the nearest plausible depth taken from the cameras' points
    (:func:`min_scene_depth`); ``kw`` as for :func:`track_support`."""
    points = points[np.isfinite(points).all(1)]
    min_depth = min_scene_depth(T_cam_world, points, StaticCheckConfig())
    return track_support(xy, visible, K, T_cam_world, min_depth=min_depth, **kw)


def _ray_point_errors(
    A: np.ndarray, B: np.ndarray, rho: np.ndarray, obs: np.ndarray, vis: np.ndarray, cap_px: float
) -> np.ndarray:
    """[N, K, G] reprojection errors of the points A + rho B (homogeneous image coordinates per
    frame, [N, K, 3] each) at the inverse depths rho [K, G]; capped, 0 where not visible."""
    h = A[:, :, None] + rho[None, :, :, None] * B[:, :, None]
    z = h[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(h[..., :2] / z[..., None] - obs[:, :, None], axis=-1)
    e = np.where(z > 1e-12, np.minimum(np.nan_to_num(e, nan=cap_px), cap_px), cap_px)
    return np.where(vis[:, :, None], e, 0.0)


def static_point_residual(
    xy: np.ndarray,  # [N, K, 2] track positions (NaN where absent)
    visible: np.ndarray,  # [N, K] bool
    K: np.ndarray,  # [N, 3, 3]
    T_cam_world: np.ndarray,  # [N, 4, 4]
    *,
    min_depth: float,
    grid: int = 64,
    cap_px: float = 20.0,
    chunk: int = 1024,
) -> np.ndarray:
    """RMS reprojection error (pixels) of each track against the static point that fits it best.

    The point lies on the ray of the track's middle visible frame, at an inverse depth in
    [0, 1 / min_depth] (0: at infinity, so that a rotating camera is covered too); the inverse depth
    is searched on a grid and refined twice around the best value. Per-frame errors are capped at
    ``cap_px`` (and a point behind a camera counts as the cap). Unlike a two-view residual, this
    sees the whole track at once: an object moving nearly along the camera's translation, or along
    its own line of sight, looks static over a few frames but drifts from any one static point over
    a long clip. Returns [K] float (NaN for tracks visible in fewer than two frames).
    """
    n, k = visible.shape
    R, t = T_cam_world[:, :3, :3], T_cam_world[:, :3, 3]
    centres = -np.einsum("nji,nj->ni", R, t)
    K_inv = np.linalg.inv(K)
    rho0 = np.linspace(0.0, 1.0 / max(min_depth, 1e-9), grid)
    out = np.full(k, np.nan)
    frames = np.arange(n)[:, None]
    for s in range(0, k, chunk):
        vis = visible[:, s : s + chunk]
        obs = np.nan_to_num(xy[:, s : s + chunk].astype(np.float64))
        m = vis.shape[1]
        first = vis.argmax(0)
        last = n - 1 - vis[::-1].argmax(0)
        anchor = np.where(vis, np.abs(frames - 0.5 * (first + last)), np.inf).argmin(0)
        cols = np.arange(m)
        ray = np.einsum("kij,kj->ki", K_inv[anchor], np.c_[obs[anchor, cols], np.ones(m)])
        direction = np.einsum("kji,kj->ki", R[anchor], ray)  # world direction of the anchor ray
        # the point at inverse depth rho, in camera f and up to the factor rho: A + rho B
        A = np.einsum("fij,fjl,kl->fki", K, R, direction)
        B = np.einsum("fij,fkj->fki", K, np.einsum("fij,kj->fki", R, centres[anchor]) + t[:, None])
        rho = np.broadcast_to(rho0, (m, grid))
        step = rho0[1] - rho0[0] if grid > 1 else 0.0
        for level in range(3):
            e = _ray_point_errors(A, B, rho, obs, vis, cap_px)
            best = (e**2).sum(0).argmin(1)
            if level < 2:
                centre = rho[cols, best]
                rho = np.clip(centre[:, None] + np.linspace(-step, step, 17)[None], 0.0, None)
                step /= 8
        count = vis.sum(0)
        rms = np.sqrt((e[:, cols, best] ** 2).sum(0) / np.maximum(count, 1))
        out[s : s + chunk] = np.where(count >= 2, rms, np.nan)
    return out
