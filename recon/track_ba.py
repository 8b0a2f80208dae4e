"""Refine structure-from-motion cameras on the dense point tracks: a robust bundle adjustment.

    cameras, points, info = refine_with_tracks(cameras, tracks, frames, masks=None)

The SfM stage fits its poses to a few thousand SIFT matches. On a short clip with a narrow field
of view, rotation and translation nearly explain each other (the bas-relief ambiguity), and the
mapper can settle a fraction of a degree away from the true rotation with a sub-pixel error. The
dense tracks (tens of thousands, spread over the whole image, many frames long) pin the poses
down much better. Each selected track is triangulated with the SfM cameras, then poses and points
are adjusted together (Ceres, through pycolmap) with a Cauchy loss, so that the tracks on moving
objects, which no static point explains, weigh little. The intrinsics stay fixed: the tracks of a
short clip constrain the focal length poorly, and the SfM stage has already chosen it with checks.

The refined poses are kept only when they stay close to the SfM ones (``max_rotation_change_deg``)
and explain the tracks better (the median reprojection error drops, or they explain a clearly larger
share of the tracks between frame pairs, ``recon.pose_checks.track_support``); otherwise the SfM
cameras are returned unchanged. The sparse points become the refined track points (the SIFT points
would not fit the new poses), with their observations, in the same gauge as the SfM stage: world =
first camera, median point depth 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from recon.colmap_io import load_pycolmap
from recon.colmap_steps import bundle_adjust, quiet_colmap
from recon.evaluate import rotation_differences_deg
from recon.morphology import dilate_masks
from recon.poses import normalize_gauge
from recon.tracks import masks_at_tracks
from recon.types import Cameras, SparsePoints, Tracks


@dataclass
class TrackBAConfig:
    enabled: bool = True
    max_tracks: int = 5000  # tracks used, drawn at random among the long enough ones
    min_length: int = 5  # frames a track must be visible in
    loss_scale_px: float = 1.0  # Cauchy loss scale, pixels (residuals well above it weigh little)
    max_iterations: int = 30  # Levenberg-Marquardt iterations (it converges in far fewer)
    max_rotation_change_deg: float = 2.0  # refined poses further from the SfM ones are rejected
    max_point_error_px: float = 2.0  # refined points with a larger mean error are not kept
    # the refined poses are also kept when they explain this much more of the tracks between frame
    # pairs (recon.pose_checks.track_support, within inlier_px), though the median error rose
    inlier_px: float = 1.0
    min_inlier_gain: float = 0.05
    mask_dilate_px: int = 3  # grow known dynamic masks by this much before dropping tracks on them
    threads: int = 1  # Ceres threads (1: the same result on every run)
    seed: int = 0


def triangulate_tracks(xy: np.ndarray, vis: np.ndarray, P: np.ndarray) -> np.ndarray:
    """DLT points [K, 3] of tracks xy [N, K, 2] (visible [N, K]) under projections P [N, 3, 4]."""
    r1 = xy[..., 0:1] * P[:, None, 2] - P[:, None, 0]  # [N, K, 4]
    r2 = xy[..., 1:2] * P[:, None, 2] - P[:, None, 1]
    A = np.stack([r1, r2], 1) * vis[:, None, :, None]  # [N, 2, K, 4]
    A = A.transpose(2, 0, 1, 3).reshape(xy.shape[1], -1, 4)
    A = A / (np.linalg.norm(A, axis=-1, keepdims=True).mean(1, keepdims=True) + 1e-12)
    # the reduced SVD gives the same V bit for bit; the full one would also build U, [K, 2N, 2N]
    # (2.3 GB for 5000 tracks over 120 frames)
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    X = vt[:, -1]
    w = X[:, 3:4]
    return X[:, :3] / np.where(np.abs(w) < 1e-12, 1e-12, w)


def _project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N, K, 2] and depths [N, K] of points X [K, 3] under P [N, 3, 4]."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], 1)
    y = np.einsum("nij,kj->nki", P, Xh)
    z = y[..., 2]
    return y[..., :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[..., None], z


def _points(rec, pids: list[int]) -> np.ndarray:
    """[P, 3] positions of the points ``pids`` of a pycolmap reconstruction (NaN where deleted)."""
    out = np.full((len(pids), 3), np.nan)
    for j, pid in enumerate(pids):
        if rec.exists_point3D(pid):
            out[j] = rec.points3D[pid].xyz
    return out


def _support(
    tracks: Tracks, K: np.ndarray, T: np.ndarray, X: np.ndarray, cfg: TrackBAConfig
) -> float:
    """Share of the tracks between frame pairs that poses T explain (points X give the nearest
    depth)."""
    from recon.pose_checks import track_support_of

    res = track_support_of(tracks.xy, tracks.visible, K, T, X, tol_px=cfg.inlier_px, seed=cfg.seed)
    return float(res["cameras"]) if res["cameras"] is not None else 0.0


def select_tracks(tracks: Tracks, masks: np.ndarray | None, cfg: Any) -> np.ndarray:
    """Indices of the tracks used: visible in ``min_length`` frames, never on a known dynamic
    pixel (grown by ``mask_dilate_px``), at most ``max_tracks`` drawn with ``seed``; ``cfg`` is
    a ``TrackBAConfig`` or a ``recon.track_sfm.TrackSfMConfig``."""
    vis = tracks.visible
    ok = vis.sum(0) >= cfg.min_length
    if masks is not None:
        dyn = dilate_masks(masks, cfg.mask_dilate_px, "square")
        ok &= ~masks_at_tracks(dyn, tracks.xy, vis).any(0)
    ids = np.flatnonzero(ok)
    if len(ids) > cfg.max_tracks:
        rng = np.random.default_rng(cfg.seed)
        ids = np.sort(rng.choice(ids, cfg.max_tracks, replace=False))
    return ids


def _track_reconstruction(
    cameras: Cameras, xy: np.ndarray, vis: np.ndarray, keep: np.ndarray, X: np.ndarray
):
    """A pycolmap reconstruction of the cameras (PINHOLE, one per frame) and the tracks ``keep``
    (positions xy [N, K, 2], visible [N, K]) as points at X [K, 3]; returns it and the point ids."""
    pycolmap = load_pycolmap()

    n = len(cameras)
    K, T = cameras.K, cameras.T_cam_world
    rec = pycolmap.Reconstruction()
    for i in range(n):
        fx, fy, cx, cy = K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]
        cam = pycolmap.Camera(
            model="PINHOLE",
            width=cameras.width,
            height=cameras.height,
            params=[fx, fy, cx, cy],
            camera_id=i + 1,
        )
        rec.add_camera_with_trivial_rig(cam)
    point_idx = np.full((n, len(keep)), -1, np.int64)
    for i in range(n):
        seen = np.flatnonzero(vis[i, keep])
        point_idx[i, seen] = np.arange(len(seen))
        img = pycolmap.Image(
            name=f"{i:05d}", keypoints=xy[i, keep[seen]], camera_id=i + 1, image_id=i + 1
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[i, :3, :3]), T[i, :3, 3])
        rec.add_image_with_trivial_frame(img, pose)
    pids = []
    for j, k in enumerate(keep):
        track = pycolmap.Track()
        for i in np.flatnonzero(vis[:, k]):
            track.add_element(i + 1, int(point_idx[i, j]))
        pids.append(rec.add_point3D(X[k], track, np.zeros(3, np.uint8)))
    return rec, pids


def _adjust(rec, pids: list[int], cfg: TrackBAConfig) -> np.ndarray:
    """Bundle-adjust ``rec`` in place under a Cauchy loss, intrinsics fixed: the points alone
    first (returned [P, 3]: the best the input poses can do), then poses and points together."""
    pycolmap = load_pycolmap()

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = float(cfg.loss_scale_px)
    ba.ceres.solver_options.max_num_iterations = int(cfg.max_iterations)
    ba.ceres.solver_options.num_threads = int(cfg.threads) if cfg.threads > 0 else -1
    with quiet_colmap(False):
        ba.refine_rig_from_world = False
        bundle_adjust(rec, ba)
        X_fit = _points(rec, pids)
        ba.refine_rig_from_world = True
        bundle_adjust(rec, ba)
    return X_fit


def _refined_points(
    X: np.ndarray,  # [P, 3]
    xy: np.ndarray,  # [N, K, 2] all selected tracks
    keep: np.ndarray,  # [P] indices into K of the adjusted points
    vis_k: np.ndarray,  # [N, P]
    err: np.ndarray,  # [N, P] reprojection errors under the refined poses
    z: np.ndarray,  # [N, P] depths under the refined poses
    frames: np.ndarray | None,
    max_error_px: float,
) -> SparsePoints:
    """The refined track points that fit (mean error within ``max_error_px``, in front of every
    camera that sees them), with their colours and observations."""
    mean_err = (err * vis_k).sum(0) / np.maximum(vis_k.sum(0), 1)
    ok = (mean_err <= max_error_px) & ((z > 0) | ~vis_k).all(0)
    sel = np.flatnonzero(ok)
    rgb = np.zeros((len(sel), 3), np.uint8)
    if frames is not None and len(sel):
        first = vis_k[:, sel].argmax(0)
        pix = xy[first, keep[sel]]
        h, w = frames.shape[1:3]
        u = np.clip(pix[:, 0].astype(int), 0, w - 1)
        v = np.clip(pix[:, 1].astype(int), 0, h - 1)
        rgb = frames[first, v, u]
    of, op = np.nonzero(vis_k[:, sel])
    obs_xy = xy[of, keep[sel][op]].astype(np.float32)
    return SparsePoints(X[sel], rgb, mean_err[sel], of, op, obs_xy)


def refine_with_tracks(
    cameras: Cameras,
    tracks: Tracks,
    frames: np.ndarray | None = None,  # [N, H, W, 3] uint8, for the points' colours
    masks: np.ndarray | None = None,  # [N, H, W] bool, True = dynamic (known masks)
    cfg: TrackBAConfig | None = None,
) -> tuple[Cameras, SparsePoints | None, dict[str, Any]]:
    """Cameras with poses refined on the tracks, their points, and what happened.

    Returns ``(cameras, None, info)`` with the input cameras when the refinement is not accepted
    (``info["accepted"]`` is False and ``info["reason"]`` says why)."""
    cfg = cfg or TrackBAConfig()
    n = len(cameras)
    if tracks.xy.shape[0] != n:
        raise ValueError(
            f"refine_with_tracks: {n} cameras but tracks for {tracks.xy.shape[0]} frames"
        )
    ids = select_tracks(tracks, masks, cfg)
    info: dict[str, Any] = {"accepted": False, "tracks": int(len(ids))}
    if len(ids) < 50:
        info["reason"] = f"too few tracks visible in {cfg.min_length}+ frames ({len(ids)})"
        return cameras, None, info
    vis = tracks.visible[:, ids]
    xy = np.where(vis[..., None], np.nan_to_num(tracks.xy[:, ids].astype(np.float64)), 0.0)
    K, T = cameras.K, cameras.T_cam_world
    P = K @ T[:, :3, :]
    X = triangulate_tracks(xy, vis, P)
    proj, z = _project(P, X)
    err = np.linalg.norm(proj - xy, axis=-1)
    # a point must lie in front of every camera that sees it and roughly explain its track
    good = ((z > 0) | ~vis).all(0) & (np.where(vis, err, 0.0).max(0) < 50.0 * cfg.loss_scale_px)
    keep = np.flatnonzero(good)
    info["triangulated"] = int(len(keep))
    if len(keep) < 50:
        info["reason"] = f"too few tracks triangulate in front of the cameras ({len(keep)})"
        return cameras, None, info

    rec, pids = _track_reconstruction(cameras, xy, vis, keep, X)
    try:
        X_fit = _adjust(rec, pids, cfg)
    except Exception as e:  # a failed adjustment leaves the SfM cameras as they are
        info["reason"] = f"bundle adjustment failed: {e}"
        return cameras, None, info
    T_new = T.copy()
    for img in rec.images.values():
        T_new[int(img.name)][:3, :] = np.asarray(img.cam_from_world().matrix(), np.float64)
    X_new = _points(rec, pids)
    # the adjustment may drop a degenerate point: compare the points both steps kept
    alive = np.isfinite(X_fit).all(1) & np.isfinite(X_new).all(1)
    keep, X_fit, X_new = keep[alive], X_fit[alive], X_new[alive]
    vis_k = vis[:, keep]
    proj, _ = _project(P, X_fit)
    before = float(np.median(np.linalg.norm(proj - xy[:, keep], axis=-1)[vis_k]))
    proj, z = _project(K @ T_new[:, :3, :], X_new)
    err_new = np.linalg.norm(proj - xy[:, keep], axis=-1)
    after = float(np.median(err_new[vis_k]))
    # the share of all tracks that the poses explain (recon.pose_checks.track_support): poses that
    # fit the far background to a tenth of a pixel and the near static structure not at all have
    # a low median error, and the adjustment that also fits the near structure raises it
    share_before = _support(tracks, K, T, X_fit, cfg)
    share_after = _support(tracks, K, T_new, X_new, cfg)
    change = rotation_differences_deg(T, T_new)
    info.update(
        {
            "median_error_px": [round(before, 4), round(after, 4)],
            "inlier_share": [round(share_before, 4), round(share_after, 4)],
            "max_rotation_change_deg": round(float(change.max()), 4),
            "median_rotation_change_deg": round(float(np.median(change[1:])) if n > 1 else 0.0, 4),
        }
    )
    better = after < before or share_after >= share_before + cfg.min_inlier_gain
    if not np.isfinite(T_new).all() or not better:
        info["reason"] = (
            f"the adjustment did not lower the median track error ({before:.3f} -> {after:.3f} "
            f"px) nor explain more of the tracks ({share_before:.3f} -> {share_after:.3f} of "
            f"them within {cfg.inlier_px} px)"
        )
        return cameras, None, info
    if change.max() > cfg.max_rotation_change_deg:
        info["reason"] = (
            f"the refined rotations moved {change.max():.2f} deg from the SfM ones "
            f"(> {cfg.max_rotation_change_deg}); the SfM cameras are kept"
        )
        return cameras, None, info

    points = _refined_points(X_new, xy, keep, vis_k, err_new, z, frames, cfg.max_point_error_px)
    T_out, points, _ = normalize_gauge(T_new, points, rescale=True)
    new = Cameras(
        K.copy(), T_out, cameras.width, cameras.height, list(cameras.names), dict(cameras.info)
    )
    info.update({"accepted": True, "reason": "refined", "points": int(len(points))})
    return new, points, info
