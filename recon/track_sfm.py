"""Structure from motion on the dense tracks: focal length, poses and static points, in rounds.

    result = solve_on_tracks(tracks, width, height, TrackSfMConfig(), masks=None)

The dense tracks cover the whole image and follow each point over many frames, where SIFT finds
a few hundred features per small frame. This path uses them as the only correspondences:

1. **Tracks**: up to ``max_tracks`` of those seen in ``min_length``+ frames (outside the known
   dynamic masks, grown), drawn at random.
2. **Two-view statistics**: for frame pairs spread over the clip, a fundamental matrix and a
   homography are fitted (RANSAC) to the tracks seen in both. Torr's GRIC of the two says whether
   a pair shows translation (recorded; ``recon.sfm`` selects the model over the whole clip, by
   how much more of the tracks the general model explains than a rotation); the noise of the
   tracks is the robust scale of the fundamental matrices' residuals; a track that is outside
   most pairs' consensus (a moving object) is left out of the first round.
3. **Focal length** from the pairs' fundamental matrices (``recon.focal``: K^T F K is an essential
   matrix for the right focal length; median over pairs), then free in the final adjustments;
   its standard deviation comes from the adjustment's covariance.
4. **Poses, incrementally**: the pair with the most essential-matrix inliers among those with
   enough parallax starts the model; the other frames are added outwards from it by PnP
   (RANSAC) on the triangulated tracks, new tracks triangulated as they gain a baseline, and the
   whole model bundle-adjusted (Ceres through pycolmap, Cauchy loss) each time it has grown by
   ``ba_growth`` and at the end with the shared focal length free.
5. **Rounds**: every track's reprojection error under the result measures how well a static
   point explains it; tracks above ``outlier_px`` (moving objects) are dropped, the rest
   triangulated again with the poses and the model adjusted again, ``rounds`` times at most.

The caller's checks decide whether the result is used (``recon.sfm``, path ``tracks``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from recon.colmap_io import load_pycolmap
from recon.colmap_steps import bundle_adjust, quiet_colmap
from recon.focal import focal_from_fundamentals
from recon.pose_checks import sampson_distance
from recon.track_ba import select_tracks, triangulate_tracks
from recon.types import SparsePoints, Tracks


@dataclass
class TrackSfMConfig:
    max_tracks: int = 4000  # tracks used, drawn at random among the long enough ones
    min_length: int = 3  # frames a track must be visible in
    mask_dilate_px: int = 3  # grow known dynamic masks by this much before dropping tracks
    ransac_px: float = 1.0  # RANSAC threshold of the two-view fits, pixels
    n_pairs: int = 16  # frame pairs for the model selection and the focal length
    max_gap: int = 8  # frames between the two of a pair (at most)
    noise_px: float = 0.5  # GRIC: track noise (pixels) when the fits do not give it
    min_static_share: float = 0.5  # tracks in fewer pairs' static consensus start out excluded
    min_general_share: float = 0.5  # pairs preferring F needed for GRIC to say "general"
    # the general model is taken only when it explains this much more of the tracks than the
    # rotation-only model (recon.pose_checks.track_support); recon.sfm applies it
    min_parallax_gain: float = 0.05
    focal_range: tuple[float, float] = (0.3, 3.0)  # of max(W, H)
    init_min_angle_deg: float = 2.0  # median triangulation angle of a good starting pair
    min_angle_deg: float = 1.0  # a track is triangulated once its rays are this far apart
    pnp_px: float = 2.0  # PnP RANSAC threshold, pixels
    min_pnp_inliers: int = 30
    max_point_px: float = 3.0  # triangulated points with a larger error are not kept
    ba_growth: float = 0.25  # bundle-adjust the growing model when it has 25% more frames ...
    ba_growth_iterations: int = 15  # ... with this many iterations
    loss_scale_px: float = 1.0  # Cauchy loss scale of the adjustments
    max_iterations: int = 50
    rounds: int = 2  # solve, drop the tracks no static point explains, adjust again
    outlier_px: float = 2.0  # mean reprojection error above which a track is dropped
    seed: int = 0


@dataclass
class TrackSfMResult:
    general: bool  # GRIC's verdict: translation observable between the frame pairs
    K: np.ndarray | None = None  # [3, 3] shared intrinsics
    T: np.ndarray | None = None  # [N, 4, 4] cam_from_world (identity where not registered)
    registered: np.ndarray | None = None  # [N] bool
    xyz: np.ndarray | None = None  # [P, 3] static track points
    point_tracks: np.ndarray | None = None  # [P] indices into the input tracks
    reproj_px: float = float("nan")  # mean reprojection error of the points
    info: dict[str, Any] = field(default_factory=dict)

    def sparse_points(self, tracks: Tracks, frames: np.ndarray | None) -> SparsePoints:
        """The points with their colours (first frame that sees them), mean reprojection error
        and observations in the registered frames."""
        ids = self.point_tracks
        vis = tracks.visible[:, ids] & self.registered[:, None]
        xy = np.nan_to_num(tracks.xy[:, ids].astype(np.float64))
        err, _ = _reproject(self.xyz, xy, vis, self.K, self.T)
        mean_err = np.where(vis, err, 0.0).sum(0) / np.maximum(vis.sum(0), 1)
        first = vis.argmax(0)
        rgb = np.zeros((len(ids), 3), np.uint8)
        if frames is not None and len(ids):
            h, w = frames.shape[1:3]
            pix = xy[first, np.arange(len(ids))]
            u = np.clip(pix[:, 0].astype(int), 0, w - 1)
            v = np.clip(pix[:, 1].astype(int), 0, h - 1)
            rgb = frames[first, v, u]
        of, op = np.nonzero(vis)
        return SparsePoints(self.xyz, rgb, mean_err, of, op, xy[of, op].astype(np.float32))


# ----------------------------------------------------------------------------- two views


def _transfer(H: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Geometric error (pixels) of the matches under H: half the symmetric transfer error, the
    distance to the nearest consistent pair of points for a small correction."""

    def apply(M: np.ndarray, x: np.ndarray) -> np.ndarray:
        y = np.c_[x, np.ones(len(x))] @ M.T
        return y[:, :2] / np.where(np.abs(y[:, 2:]) < 1e-12, 1e-12, y[:, 2:])

    d1 = np.linalg.norm(apply(H, xa) - xb, axis=1)
    d2 = np.linalg.norm(apply(np.linalg.inv(H), xb) - xa, axis=1)
    return np.sqrt((d1**2 + d2**2) / 4.0)


def gric(residuals: np.ndarray, sigma: float, d: int, k: int, r: int = 4) -> float:
    """Torr's GRIC of a model of dimension ``d`` with ``k`` parameters on ``r``-dimensional data
    (4 for two-view matches): robust residual cost plus model-complexity penalties."""
    n = len(residuals)
    rho = np.minimum((residuals / sigma) ** 2, 2.0 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


def two_view(xa: np.ndarray, xb: np.ndarray, cfg: TrackSfMConfig) -> dict[str, Any] | None:
    """F and H fitted to matches xa -> xb [M, 2] and the matches' residuals under each (pixels);
    None when either fit fails."""
    if len(xa) < 16:
        return None
    cv2.setRNGSeed(cfg.seed)
    F, _ = cv2.findFundamentalMat(xa, xb, cv2.FM_RANSAC, cfg.ransac_px, 0.999)
    H, _ = cv2.findHomography(xa, xb, cv2.RANSAC, cfg.ransac_px)
    if F is None or F.shape[0] < 3 or H is None or abs(np.linalg.det(H)) < 1e-12:
        return None
    F = F[:3]
    return {
        "F": F,
        "H": H,
        "eF": sampson_distance(F, xa, xb),
        "eH": _transfer(H, xa, xb),
        "matches": len(xa),
    }


def _pairs(n: int, n_pairs: int, max_gap: int) -> list[tuple[int, int]]:
    """Up to ``n_pairs`` (a, a + gap) pairs spread over ``n`` frames, the widest gap first."""
    gap = int(max(1, min(max_gap, n - 1)))
    starts = np.unique(np.linspace(0, n - 1 - gap, min(n_pairs, n - gap)).round().astype(int))
    return [(int(a), int(a) + gap) for a in starts]


def motion_model(
    xy: np.ndarray, vis: np.ndarray, width: int, height: int, cfg: TrackSfMConfig
) -> dict[str, Any]:
    """GRIC model selection over frame pairs, the focal length of the general pairs, and every
    track's share of the pairs in whose fundamental-matrix consensus it is (the largest rigid
    motion of a pair is the static scene's; a moving object's tracks fall outside it)."""
    n, m = vis.shape
    fits = []
    inlier = np.zeros(m)
    seen = np.zeros(m)
    for a, b in _pairs(n, cfg.n_pairs, cfg.max_gap) if n >= 2 else []:
        both = np.flatnonzero(vis[a] & vis[b])
        tv = two_view(xy[a, both], xy[b, both], cfg)
        if tv is None:
            continue
        fits.append((a, b, tv))
        inlier[both] += tv["eF"] < cfg.ransac_px
        seen[both] += 1
    # the track noise: the fundamental matrices' residuals on their consensus (robust scale)
    res = np.concatenate([tv["eF"][tv["eF"] < cfg.ransac_px] for *_, tv in fits] or [[]])
    sigma = float(np.clip(1.4826 * np.median(res) if len(res) else cfg.noise_px, 0.05, 2.0))
    pairs, Fs = [], []
    for a, b, tv in fits:
        gF = gric(tv["eF"], sigma, d=3, k=7)
        gH = gric(tv["eH"], sigma, d=2, k=8)
        pairs.append([a, b, bool(gF < gH), round(gH - gF, 1), tv["matches"]])
        if gF < gH:
            Fs.append(tv["F"])
    share = float(np.mean([p[2] for p in pairs])) if pairs else 0.0
    out: dict[str, Any] = {
        "pairs": pairs,
        "noise_px": round(sigma, 4),
        "general_share": round(share, 3),
        "general": bool(pairs) and share >= cfg.min_general_share,
        "static_share": np.where(seen > 0, inlier / np.maximum(seen, 1), 1.0),
    }
    if Fs:
        f, agreement = focal_from_fundamentals(Fs, width, height, cfg.focal_range)
        out.update({"focal_px": f, "focal_agreement": round(agreement, 3)})
    return out


# ----------------------------------------------------------------------------- geometry helpers


def _rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(T[:3, :3])[0], T[:3, 3:].copy()


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T


def _centre(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


def _triangulate(xy: np.ndarray, vis: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """DLT points [M, 3] of tracks xy [N, M, 2] (visible [N, M]) under K and poses T [N, 4, 4]."""
    return triangulate_tracks(xy, vis, K @ T[:, :3, :])


def _reproject(
    X: np.ndarray, xy: np.ndarray, vis: np.ndarray, K: np.ndarray, T: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Errors [N, M] (inf where behind; 0 where not visible) and depths [N, M]."""
    Xc = np.einsum("nij,mj->nmi", T[:, :3, :3], X) + T[:, None, :3, 3]
    z = Xc[..., 2]
    uv = np.einsum("ij,nmj->nmi", K, Xc)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = uv[..., :2] / z[..., None]
        e = np.linalg.norm(p - xy, axis=-1)
    e = np.where(z > 0, np.nan_to_num(e, nan=np.inf), np.inf)
    return np.where(vis, e, 0.0), z


def _max_angle_deg(X: np.ndarray, vis: np.ndarray, T: np.ndarray) -> np.ndarray:
    """[M] largest angle between the rays from the observing cameras to each point."""
    C = np.stack([_centre(t) for t in T])  # [N, 3]
    d = X[None] - C[:, None]  # [N, M, 3]
    d /= np.linalg.norm(d, axis=-1, keepdims=True) + 1e-12
    # the angle to the mean ray direction, doubled, is a cheap bound of the largest pair angle
    mean = (d * vis[..., None]).sum(0)
    mean /= np.linalg.norm(mean, axis=-1, keepdims=True) + 1e-12
    cos = np.clip(np.einsum("nmi,mi->nm", d, mean), -1.0, 1.0)
    ang = np.where(vis, np.degrees(np.arccos(cos)), 0.0)
    return 2.0 * ang.max(0)


# ----------------------------------------------------------------------------- bundle adjustment


def bundle_adjust_tracks(
    xy: np.ndarray,  # [N, M, 2]
    vis: np.ndarray,  # [N, M] observations used
    K: np.ndarray,
    T: np.ndarray,  # [N, 4, 4]
    X: np.ndarray,  # [M, 3]
    frames: np.ndarray,  # [F] frame indices to adjust (registered)
    cfg: TrackSfMConfig,
    refine_focal: bool,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Poses of ``frames``, points and the shared focal length adjusted together under a Cauchy
    loss (one SIMPLE_PINHOLE camera, principal point fixed); returns (K, T, X, the focal
    length's standard deviation in pixels, NaN unless ``refine_focal``)."""
    pycolmap = load_pycolmap()

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="SIMPLE_PINHOLE",
        width=int(round(2 * K[0, 2])),
        height=int(round(2 * K[1, 2])),
        params=[K[0, 0], K[0, 2], K[1, 2]],
        camera_id=1,
    )
    rec.add_camera_with_trivial_rig(cam)
    pts = np.flatnonzero(vis[frames].sum(0) >= 2)
    index = np.full((len(T), len(X)), -1, np.int64)
    for i in map(int, frames):
        seen = pts[vis[i, pts]]
        index[i, seen] = np.arange(len(seen))
        img = pycolmap.Image(
            name=f"{i:05d}", keypoints=xy[i, seen].astype(np.float64), camera_id=1, image_id=i + 1
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[i, :3, :3]), T[i, :3, 3])
        rec.add_image_with_trivial_frame(img, pose)
    pid = {}
    for m in pts:
        track = pycolmap.Track()
        for i in frames[vis[frames, m]]:
            track.add_element(int(i) + 1, int(index[i, m]))
        pid[m] = rec.add_point3D(X[m], track, np.zeros(3, np.uint8))
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = bool(refine_focal)
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = float(cfg.loss_scale_px)
    ba.ceres.solver_options.max_num_iterations = int(iterations)
    ba.ceres.solver_options.num_threads = 1
    focal_std = float("nan")
    with quiet_colmap(False):
        adjuster = bundle_adjust(rec, ba, ceres=refine_focal)
        if refine_focal and adjuster is not None:
            focal_std = _focal_std(rec, adjuster)
    T2, X2 = T.copy(), X.copy()
    for img in rec.images.values():
        T2[int(img.name)][:3, :] = np.asarray(img.cam_from_world().matrix(), np.float64)
    for m, p in pid.items():
        if rec.exists_point3D(p):
            X2[m] = rec.points3D[p].xyz
    K2 = K.copy()
    f = float(rec.cameras[1].params[0])
    K2[0, 0] = K2[1, 1] = f
    return K2, T2, X2, focal_std


def _focal_std(rec, adjuster) -> float:
    """Standard deviation (pixels) of the adjusted focal length: its variance from the
    adjustment's covariance (unit pixel noise) scaled by the robust variance of the residuals."""
    pycolmap = load_pycolmap()

    try:
        cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, adjuster)
        var = cov.get_other_params_cov(rec.cameras[1].params) if cov is not None else None
    except Exception:  # an ill-conditioned problem: no uncertainty rather than no cameras
        return float("nan")
    if var is None or np.size(var) == 0:
        return float("nan")
    errors = [p.error for p in rec.points3D.values()]
    sigma = 1.4826 * float(np.median(errors)) if errors else 1.0
    return float(np.sqrt(max(float(np.asarray(var).ravel()[0]), 0.0)) * sigma)


# ----------------------------------------------------------------------------- incremental solve


def _start_pair(
    xy: np.ndarray, vis: np.ndarray, K: np.ndarray, cfg: TrackSfMConfig
) -> tuple[int, int, np.ndarray, np.ndarray] | None:
    """(a, b, T_b, inlier tracks) of the best starting pair: most essential-matrix inliers
    among pairs with a median triangulation angle of ``init_min_angle_deg``, else the widest."""
    n = len(xy)
    best, best_score = None, -1.0
    gaps = sorted({g for g in (cfg.max_gap, cfg.max_gap // 2, n - 1) if 1 <= g <= n - 1})
    for g in gaps:
        for a in np.unique(np.linspace(0, n - 1 - g, min(6, n - g)).round().astype(int)):
            b = int(a + g)
            both = np.flatnonzero(vis[a] & vis[b])
            if len(both) < 50:
                continue
            xa, xb = xy[a, both].astype(np.float64), xy[b, both].astype(np.float64)
            cv2.setRNGSeed(cfg.seed)
            E, inl = cv2.findEssentialMat(xa, xb, K, cv2.RANSAC, 0.999, cfg.ransac_px)
            if E is None or E.shape != (3, 3):
                continue
            _, R, t, inl = cv2.recoverPose(E, xa, xb, K, mask=inl.copy())
            sel = inl.ravel() > 0
            if sel.sum() < 30:
                continue
            Tb = np.eye(4)
            Tb[:3, :3], Tb[:3, 3] = R, t.ravel()
            Ts = np.stack([np.eye(4), Tb])
            obs = np.stack([xa[sel], xb[sel]])
            X = _triangulate(obs, np.ones(obs.shape[:2], bool), K, Ts)
            ang = _max_angle_deg(X, np.ones(obs.shape[:2], bool), Ts)
            med = float(np.median(ang))
            score = sel.sum() * min(1.0, med / cfg.init_min_angle_deg) ** 2
            if score > best_score:
                best_score, best = score, (int(a), b, Tb, both[sel])
    return best


def incremental(
    xy: np.ndarray,
    vis: np.ndarray,
    K: np.ndarray,
    cfg: TrackSfMConfig,
    init: tuple[np.ndarray, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict] | None:
    """(K, poses [N, 4, 4], registered [N], points [M, 3], triangulated [M], info) for tracks
    xy [N, M, 2] (visible [N, M]) from a starting focal length. ``init`` (poses, registered,
    points, triangulated) of the same tracks: start from this model instead of a starting pair
    (the later rounds, with the dropped tracks marked not triangulated) and adjust it."""
    n, m = vis.shape
    X = np.zeros((m, 3))
    tri = np.zeros(m, bool)
    focal_std = float("nan")
    if init is None:
        start = _start_pair(xy, vis, K, cfg)
        if start is None:
            return None
        a, b, Tb, inl = start
        T = np.tile(np.eye(4), (n, 1, 1))
        T[b] = Tb
        reg = np.zeros(n, bool)
        reg[[a, b]] = True
    else:
        T, reg, X, tri = (a.copy() for a in init)

    def triangulate_new(only: np.ndarray | None = None) -> None:
        ok_tracks = ~tri if only is None else ~tri & only
        cand = np.flatnonzero(ok_tracks & (vis[reg].sum(0) >= 2))
        if not len(cand):
            return
        v = vis[:, cand] & reg[:, None]
        Xn = _triangulate(xy[:, cand], v, K, T)
        err, _ = _reproject(Xn, xy[:, cand], v, K, T)
        ok = (err.max(0) < cfg.max_point_px) & (_max_angle_deg(Xn, v, T) >= cfg.min_angle_deg)
        X[cand[ok]] = Xn[ok]
        tri[cand[ok]] = True

    def adjust(refine_focal: bool = False, iterations: int = cfg.max_iterations) -> None:
        nonlocal K, T, focal_std
        obs = vis & reg[:, None] & tri[None]
        K, T, X[:], focal_std = bundle_adjust_tracks(
            xy, obs, K, T, X, np.flatnonzero(reg), cfg, refine_focal, iterations
        )
        err, _ = _reproject(X, xy, obs, K, T)
        tri[:] &= np.where(obs, err, 0.0).max(0) < cfg.max_point_px

    failed: list[int] = []
    if init is None:
        # the starting pair's inliers first (the others wait for a baseline)
        first = np.zeros(m, bool)
        first[inl] = True
        triangulate_new(first)
        adjust()
        triangulate_new()
        order = list(range(a + 1, b)) + [
            i for k in range(1, n) for i in (b + k, a - k) if 0 <= i < n and not (a < i < b)
        ]
        adjusted_at = int(reg.sum())
        for i in order:
            if not _register(i, xy, vis, K, T, reg, X, tri, cfg):
                failed.append(i)
                continue
            triangulate_new()
            # adjust as the model grows by a share (the cost stays near linear in the frames)
            if reg.sum() >= adjusted_at * (1.0 + cfg.ba_growth):
                adjust(iterations=cfg.ba_growth_iterations)
                triangulate_new()
                adjusted_at = int(reg.sum())
    adjust(refine_focal=True)
    triangulate_new()
    adjust(refine_focal=True)
    info = {
        "start_pair": [a, b] if init is None else "previous round",
        "failed_frames": failed,
        "focal_std_px": focal_std,
    }
    return K, T, reg, X, tri, info


def _register(
    i: int,
    xy: np.ndarray,
    vis: np.ndarray,
    K: np.ndarray,
    T: np.ndarray,
    reg: np.ndarray,
    X: np.ndarray,
    tri: np.ndarray,
    cfg: TrackSfMConfig,
) -> bool:
    """Pose of frame ``i`` by PnP (RANSAC, then Levenberg-Marquardt on the inliers) on its
    triangulated tracks, from the nearest registered frame's pose; written to T[i], reg[i]."""
    obs = np.flatnonzero(vis[i] & tri)
    if len(obs) < cfg.min_pnp_inliers:
        return False
    done = np.flatnonzero(reg)
    rvec, tvec = _rt(T[done[np.argmin(np.abs(done - i))]])
    ok, rvec, tvec, pin = cv2.solvePnPRansac(
        X[obs],
        xy[i, obs].astype(np.float64),
        K,
        None,
        rvec,
        tvec,
        useExtrinsicGuess=True,
        iterationsCount=200,
        reprojectionError=cfg.pnp_px,
        confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok or pin is None or len(pin) < cfg.min_pnp_inliers:
        return False
    pin = pin.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(
        X[obs[pin]], xy[i, obs[pin]].astype(np.float64), K, None, rvec, tvec
    )
    T[i] = _pose(rvec, tvec)
    reg[i] = True
    return True


def solve_on_tracks(
    tracks: Tracks,
    width: int,
    height: int,
    cfg: TrackSfMConfig | None = None,
    *,
    masks: np.ndarray | None = None,  # [N, H, W] bool, True = dynamic
    start_focal_px: float = 0.0,  # start the focal length here (0: the F matrices' estimate)
) -> TrackSfMResult:
    """The cameras solved on the tracks and what was measured on the way (``info``); ``T`` is
    None when no pair of frames can start the model (see the module docstring)."""
    cfg = cfg or TrackSfMConfig()
    ids = select_tracks(tracks, masks, cfg)
    vis = tracks.visible[:, ids]
    xy = np.where(vis[..., None], np.nan_to_num(tracks.xy[:, ids].astype(np.float64)), 0.0)
    info: dict[str, Any] = {"tracks": int(len(ids))}
    mm = motion_model(xy, vis, width, height, cfg)
    static_share = mm.pop("static_share")
    info["motion_model"] = mm
    f = start_focal_px or mm.get("focal_px", float("nan"))
    if not np.isfinite(f):
        f = 1.2 * max(width, height)
        info["focal_source"] = "prior 1.2 max(W, H) (no focal from the fundamental matrices)"
    else:
        info["focal_source"] = "given start" if start_focal_px else "fundamental matrices"
    info["start_focal_px"] = float(f)
    K = np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])
    # round 0 leaves out the tracks outside most pairs' rigid consensus
    use = static_share >= cfg.min_static_share
    info["consensus_tracks"] = int(use.sum())
    if use.sum() < 100:
        use[:] = True
    rounds = []
    result = None
    init = None
    for r in range(cfg.rounds):
        solved = incremental(xy, vis & use[None], K, cfg, init)
        if solved is None:
            rounds.append({"round": r, "failed": "no starting pair"})
            break
        K_r, T, reg, X, tri, rinfo = solved  # only used tracks have observations: tri <= use
        # every used track's error under the result: static points explain theirs
        v = vis & reg[:, None] & use[None]
        Xall = _triangulate(xy, v, K_r, T)
        err, _ = _reproject(Xall, xy, v, K_r, T)
        mean_err = np.where(v.sum(0) >= 2, err.sum(0) / np.maximum(v.sum(0), 1), 0.0)
        mean_err = np.nan_to_num(mean_err, nan=np.inf, posinf=1e6)
        outliers = use & (mean_err > cfg.outlier_px)
        obs = v & tri[None]
        e_pts, _ = _reproject(X, xy, obs, K_r, T)
        reproj = float(e_pts[obs].mean()) if obs.any() else float("nan")
        rounds.append(
            {
                "round": r,
                **rinfo,
                "tracks": int(use.sum()),
                "registered": int(reg.sum()),
                "points": int(tri.sum()),
                "f_px": round(float(K_r[0, 0]), 2),
                "reproj_px": round(reproj, 4),
                "outlier_tracks": int(outliers.sum()),
            }
        )
        result = TrackSfMResult(
            general=mm["general"],
            K=K_r,
            T=T,
            registered=reg,
            xyz=X[tri],
            point_tracks=ids[tri],
            reproj_px=reproj,
        )
        K = K_r  # the principal point stays at the centre in the adjustments
        if outliers.sum() < 0.01 * use.sum() or r == cfg.rounds - 1:
            break
        use &= ~outliers
        init = (T, reg, X, tri & use)
    info["rounds"] = rounds
    if result is None:
        return TrackSfMResult(general=mm["general"], info=info)
    info["focal_px"] = float(result.K[0, 0])
    info["focal_std_px"] = rounds[-1]["focal_std_px"]
    result.info = info
    return result
