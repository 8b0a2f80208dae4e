"""Rotation-only camera model for static cameras and pure pans.

When the camera only rotates (or barely translates compared with the scene depth), every pair of
frames is related by the infinite homography ``H_ab = K R_b R_a^T K^-1``. Structure from motion
is degenerate there (no baseline: the focal length runs away, triangulation fails), but the
rotations and the shared focal length are well defined. They are estimated from point matches
(dense flow, static pixels when masks are known): robust homographies between nearby frames, an
initial focal length from how close ``K^-1 H K`` is to a rotation, chained rotations, then a joint
least-squares refinement of the focal length and all rotations over many pairs. Depth is not
observable: sparse points are put on a far shell (a sphere of radius ``shell_radius`` around the
camera centre), and cameras all sit at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from recon.focal import focal_from_homographies
from recon.pose_checks import FlowMatchConfig, border_band, flow_matches


@dataclass(frozen=True)
class RotationModelConfig:
    gaps: tuple[int, ...] = (1, 3, 6)  # frame pairs (i, i + gap) used
    max_matches: int = 300  # per pair, after RANSAC
    ransac_px: float = 2.0
    tol_px: float = 2.0  # a match is explained when its residual is below this
    min_rotation_deg: float = 4.0  # below this total rotation the focal length is not observable
    focal_range: tuple[float, float] = (0.3, 3.0)  # search range for f / max(W, H)
    border_frac: float = 0.2  # without masks, homographies are fitted to this border band
    shell_radius: float = 1.0  # radius of the far shell holding the sparse points
    shell_step: int = 16  # pixel spacing of shell points on key frames
    flow: FlowMatchConfig = field(default_factory=lambda: FlowMatchConfig(step=6))
    seed: int = 0


def _K(f: float, w: int, h: int) -> np.ndarray:
    return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R


def _project(K: np.ndarray, R_rel: np.ndarray, rays: np.ndarray) -> np.ndarray:
    P = rays @ R_rel.T @ K.T
    return P[:, :2] / P[:, 2:3]


def rotation_residuals(
    xa: np.ndarray, xb: np.ndarray, R_a: np.ndarray, R_b: np.ndarray, K: np.ndarray
) -> np.ndarray:  # [M] pixels
    """Transfer error of matches a -> b under a pure rotation (``R_*`` are camera-from-world)."""
    rays = np.c_[xa, np.ones(len(xa))] @ np.linalg.inv(K).T
    return np.linalg.norm(_project(K, R_b @ R_a.T, rays) - xb, axis=1)


def fit_rotation_model(
    frames: np.ndarray,  # [N, H, W, 3] uint8
    *,
    masks: np.ndarray | None = None,  # [N, H, W] bool, True = dynamic
    focal: float | None = None,  # known focal length in pixels (else estimated)
    focal_prior: float | None = None,  # used when the rotation is too small to estimate it
    cfg: RotationModelConfig = RotationModelConfig(),
    progress: bool = False,
) -> tuple[np.ndarray, float, dict, list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """Rotations ``R_cam_world [N, 3, 3]`` (frame 0 = identity), focal length, info, and the matches
    used."""
    from tqdm import tqdm

    n, h, w = frames.shape[:3]
    rng = np.random.default_rng(cfg.seed)
    pairs: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    Hs: dict[tuple[int, int], np.ndarray] = {}
    jobs = [(i, i + g) for g in cfg.gaps for i in range(n - g)]
    band = border_band(h, w, cfg.border_frac)
    for a, b in tqdm(jobs, desc="rotation model: matches", disable=not progress, leave=False):
        keep = None if masks is None else ~masks[a]
        xa, xb = flow_matches(frames[a], frames[b], cfg.flow, keep)
        if len(xa) < 8:
            continue
        # Without masks, fit the homography to the image border (where the static scene is; a
        # followed subject can fill the centre), then take its inliers anywhere in the image.
        seed = (
            np.ones(len(xa), bool)
            if masks is not None
            else band[xa[:, 1].astype(int), xa[:, 0].astype(int)]
        )
        if seed.sum() < 8:
            seed[:] = True
        H, _ = cv2.findHomography(
            xa[seed], xb[seed], cv2.RANSAC, cfg.ransac_px, maxIters=2000, confidence=0.999
        )
        if H is None:
            continue
        p = np.c_[xa, np.ones(len(xa))] @ H.T
        inl = np.linalg.norm(p[:, :2] / p[:, 2:3] - xb, axis=1) < cfg.ransac_px
        xa, xb = xa[inl], xb[inl]
        if len(xa) < 8:
            continue
        if len(xa) > cfg.max_matches:
            sel = rng.choice(len(xa), cfg.max_matches, replace=False)
            xa, xb = xa[sel], xb[sel]
        pairs.append((a, b, xa, xb))
        Hs[(a, b)] = H / np.cbrt(np.linalg.det(H))  # unit determinant, either sign

    info: dict = {"pairs": len(pairs), "pairs_tried": len(jobs)}
    # chain consecutive homographies (identity where a pair failed: the camera is assumed still)
    chain = [np.eye(3)]
    missing = 0
    for i in range(n - 1):
        H = Hs.get((i, i + 1))
        if H is None:
            missing += 1
            H = np.eye(3)
        chain.append(H @ chain[-1])
    info["consecutive_pairs_missing"] = missing

    # focal length: from the longest-range homographies and the chain, if the camera rotates enough
    s = max(w, h)
    prior = focal_prior if focal_prior else 1.2 * s
    f0 = focal if focal else prior
    # How far the view turns: the image centre's displacement under the chained homographies,
    # as an angle at the prior focal length (robust to the non-rotational noise of a chained H,
    # which the rotation extracted from K^-1 H K would inflate).
    centre = np.array([w / 2.0, h / 2.0, 1.0])
    moved = [c @ centre for c in chain]
    span = max(np.degrees(np.arctan(np.linalg.norm(m[:2] / m[2] - centre[:2]) / f0)) for m in moved)
    info["rotation_span_deg"] = float(span)
    estimate_f = focal is None and span >= cfg.min_rotation_deg and len(pairs) > 0
    if estimate_f:
        long_pairs = [H for (a, b), H in Hs.items() if b - a == max(cfg.gaps)] or list(Hs.values())
        spread = [chain[k] for k in np.linspace(1, n - 1, min(8, n - 1)).round().astype(int)]
        f0 = focal_from_homographies(long_pairs + spread, w, h, cfg.focal_range)
    info["focal_source"] = (
        "given"
        if focal
        else ("estimated" if estimate_f else "prior (rotation too small to estimate it)")
    )

    K0 = _K(f0, w, h)
    Ki = np.linalg.inv(K0)
    R_init = np.stack(
        [_nearest_rotation(Ki @ c @ K0) for c in chain]
    )  # camera i from camera 0 = world
    R, f = _refine(R_init, f0, pairs, w, h, estimate_f, cfg)

    K = _K(f, w, h)
    res = (
        np.concatenate([rotation_residuals(xa, xb, R[a], R[b], K) for a, b, xa, xb in pairs])
        if pairs
        else np.zeros(0)
    )
    info.update(
        {
            "focal_px": float(f),
            "inlier_frac": float((res < cfg.tol_px).mean()) if res.size else float("nan"),
            "median_residual_px": float(np.median(res)) if res.size else float("nan"),
        }
    )
    return R, float(f), info, pairs


def _refine(
    R_init: np.ndarray,
    f0: float,
    pairs: list,
    w: int,
    h: int,
    estimate_f: bool,
    cfg: RotationModelConfig,
) -> tuple[np.ndarray, float]:
    n = len(R_init)
    if not pairs or n < 2:
        return R_init, f0
    rv0 = Rotation.from_matrix(R_init[1:]).as_rotvec().ravel()
    x0 = np.r_[np.log(f0), rv0] if estimate_f else rv0
    off = 1 if estimate_f else 0
    m_total = sum(len(p[2]) for p in pairs)

    def unpack(x):
        f = np.exp(x[0]) if estimate_f else f0
        R = np.concatenate(
            [np.eye(3)[None], Rotation.from_rotvec(x[off:].reshape(-1, 3)).as_matrix()]
        )
        return R, f

    homogeneous = [np.c_[xa, np.ones(len(xa))] for _, _, xa, _ in pairs]  # built once, not per call

    def fun(x):
        R, f = unpack(x)
        K = _K(f, w, h)
        Ki = np.linalg.inv(K)
        out = []
        for (a, b, _, xb), xh in zip(pairs, homogeneous):
            rays = xh @ Ki.T
            out.append((_project(K, R[b] @ R[a].T, rays) - xb).ravel())
        return np.concatenate(out)

    sparsity = lil_matrix((2 * m_total, len(x0)), dtype=np.int8)
    row = 0
    for a, b, xa, _ in pairs:
        rows = slice(row, row + 2 * len(xa))
        if estimate_f:
            sparsity[rows, 0] = 1
        for i in (a, b):
            if i > 0:
                c = off + 3 * (i - 1)
                sparsity[rows, c : c + 3] = 1
        row += 2 * len(xa)
    lo = np.full(len(x0), -np.inf)
    hi = np.full(len(x0), np.inf)
    if estimate_f:
        s = max(w, h)
        lo[0], hi[0] = np.log(cfg.focal_range[0] * s), np.log(cfg.focal_range[1] * s)
        x0[0] = np.clip(x0[0], lo[0] + 1e-9, hi[0] - 1e-9)
    sol = least_squares(
        fun,
        x0,
        bounds=(lo, hi),
        jac_sparsity=sparsity,
        loss="huber",
        f_scale=cfg.tol_px,
        x_scale="jac",
        max_nfev=50,
    )
    return unpack(sol.x)


def far_shell_points(
    frames: np.ndarray,  # [N, H, W, 3] uint8
    R_cam_world: np.ndarray,  # [N, 3, 3]
    K: np.ndarray,  # [3, 3]
    *,
    masks: np.ndarray | None = None,  # [N, H, W] bool
    radius: float = 1.0,
    step: int = 16,
    key_every: int = 5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points on a sphere of ``radius`` around the (common) camera centre, sampled on key frames.

    Returns ``xyz [P, 3]``, ``rgb [P, 3] uint8``, ``frame [P]`` and ``xy [P, 2]`` (where each was
    sampled).
    """
    n, h, w = frames.shape[:3]
    ys, xs = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    ys, xs = ys.ravel(), xs.ravel()
    pix = np.stack([xs + 0.5, ys + 0.5], 1)
    rays = np.c_[pix, np.ones(len(pix))] @ np.linalg.inv(K).T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    out_xyz, out_rgb, out_f, out_xy = [], [], [], []
    for i in range(0, n, max(1, key_every)):
        keep = np.ones(len(pix), bool) if masks is None else ~masks[i][ys, xs]
        out_xyz.append(radius * rays[keep] @ R_cam_world[i])  # world = R^T (camera ray)
        out_rgb.append(frames[i][ys[keep], xs[keep]])
        out_f.append(np.full(int(keep.sum()), i))
        out_xy.append(pix[keep])
    return (
        np.concatenate(out_xyz),
        np.concatenate(out_rgb),
        np.concatenate(out_f),
        np.concatenate(out_xy),
    )
