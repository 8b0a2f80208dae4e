"""Accuracy figures of the geometry stage against ground truth (used by tests and benchmarks).

- ``track_epe``: median end-point error (pixels) of predicted tracks against ground-truth tracks
  of the same query points, over the (frame, track) pairs where the ground truth is visible, the
  prediction exists (visible) and ``mask`` selects the track (e.g. static tracks only). A
  track's query frame (its first visible frame, where it is exact by construction) is left out.
- ``track_metrics``: the same plus mean EPE, the fraction of ground-truth-visible pairs the
  prediction covers (so dropping hard tracks cannot buy a low EPE unnoticed), the fraction within
  1 px, and the fraction of predicted-visible pairs that are truly visible.
- ``depth_abs_rel``: mean |s * pred - gt| / gt over ``valid`` pixels after median scale
  alignment, s = median(gt / pred) over those pixels (depth from a monocular geometry stage is
  only known up to scale).
"""

from __future__ import annotations

import numpy as np

from recon.types import Tracks


def query_points(tracks: Tracks) -> np.ndarray:
    """(frame, x, y) of each track's first visible position. Returns [K, 3] float64.

    Tracks that are never visible get frame 0 and NaN coordinates.
    """
    vis = tracks.visible
    first = np.argmax(vis, axis=0)
    k = np.arange(vis.shape[1])
    xy = tracks.xy[first, k].astype(np.float64)
    xy[~vis.any(axis=0)] = np.nan
    return np.concatenate([first[:, None].astype(np.float64), xy], axis=1)


def _pairs(
    pred: Tracks, gt: Tracks, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if pred.xy.shape != gt.xy.shape or pred.visible.shape != gt.visible.shape:
        raise ValueError(
            f"predicted tracks {pred.xy.shape} and ground truth {gt.xy.shape} "
            "must have the same [N, K, 2] shape"
        )
    k = pred.xy.shape[1]
    sel = np.ones(k, bool) if mask is None else np.asarray(mask, bool)
    if sel.shape != (k,):
        raise ValueError(f"track mask must be [K] = [{k}] bool, got {sel.shape}")
    gt_vis = gt.visible & sel[None, :]
    # each track's query frame (its first visible one) is exact by construction: not scored
    first = np.argmax(pred.visible, axis=0)
    gt_vis[first, np.arange(k)] = False
    both = gt_vis & pred.visible & np.isfinite(pred.xy).all(axis=2)
    err = np.linalg.norm(pred.xy[both].astype(np.float64) - gt.xy[both], axis=1)
    return err, gt_vis, both


def track_epe(pred: Tracks, gt: Tracks, mask: np.ndarray | None = None) -> float:
    """Median end-point error in pixels over pairs visible in both (NaN if there are none).

    pred, gt: Tracks of the same K queries (xy [N, K, 2]); mask: [K] bool selects tracks.
    """
    err, _, _ = _pairs(pred, gt, mask)
    return float(np.median(err)) if len(err) else float("nan")


def track_metrics(pred: Tracks, gt: Tracks, mask: np.ndarray | None = None) -> dict[str, float]:
    """EPE median/mean, coverage, fraction of errors under 1 px, and visibility precision."""
    err, gt_vis, both = _pairs(pred, gt, mask)
    k = pred.xy.shape[1]
    sel = np.ones(k, bool) if mask is None else np.asarray(mask, bool)
    pred_vis = pred.visible & sel[None, :]
    return {
        "epe_median": float(np.median(err)) if len(err) else float("nan"),
        "epe_mean": float(err.mean()) if len(err) else float("nan"),
        "within_1px": float((err < 1.0).mean()) if len(err) else float("nan"),
        "coverage": float(both.sum() / max(gt_vis.sum(), 1)),
        "visible_precision": float((pred_vis & gt.visible).sum() / max(pred_vis.sum(), 1)),
        "pairs": int(len(err)),
    }


def depth_abs_rel(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean absolute relative depth error after median scale alignment.

    pred, gt: [N, H, W] (or any equal shapes) depths; valid: same shape bool. Pixels where
    pred <= 0, gt <= 0 or either is not finite are left out. Returns NaN if no pixel is left.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(
            f"depth_abs_rel: predicted depth {pred.shape} "
            f"and ground truth {gt.shape} differ in shape"
        )
    ok = np.isfinite(pred) & np.isfinite(gt) & (pred > 0) & (gt > 0)
    if valid is not None:
        if valid.shape != gt.shape:
            raise ValueError(f"depth_abs_rel: valid mask {valid.shape} must match depth {gt.shape}")
        ok &= valid
    if not ok.any():
        return float("nan")
    p, g = pred[ok], gt[ok]
    s = np.median(g / p)
    return float(np.mean(np.abs(s * p - g) / g))


def rotation_differences_deg(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """[N] degrees between the rotations relative to frame 0 (R_i R_0^T) of two pose sets
    [N, 4, 4] cam_from_world, which removes the arbitrary world frame of either."""
    Ra, Rb = T_a[:, :3, :3], T_b[:, :3, :3]
    d = np.einsum("nij,nkj->nik", Ra @ Ra[0].T, Rb @ Rb[0].T)  # rel_a rel_b^T
    cos = np.clip((np.trace(d, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def camera_errors(pred, gt) -> dict[str, float]:
    """Rotation, focal-length and translation-direction errors of estimated cameras.

    pred, gt: ``Cameras`` of the same N frames. Rotations are compared relative to the first frame
    (R_i R_0^T), which removes the arbitrary world frame of either; translation directions are the
    camera-centre displacements from frame 0 expressed in camera 0 (scale-free; skipped where the
    ground-truth camera barely moved). Returns median / max rotation error (degrees), median
    relative focal error |f - f_gt| / f_gt, and median translation-direction error (degrees).
    """
    if len(pred) != len(gt):
        raise ValueError(f"camera_errors: {len(pred)} estimated vs {len(gt)} ground-truth cameras")
    rot = rotation_differences_deg(pred.T_cam_world, gt.T_cam_world)
    fp = pred.K[:, [0, 1], [0, 1]].mean(1) * (gt.width / pred.width)
    fg = gt.K[:, [0, 1], [0, 1]].mean(1)
    focal = np.abs(fp - fg) / fg

    def centres_in_cam0(c) -> np.ndarray:  # [N, 3] centre of camera i in camera 0's frame
        Twc = np.linalg.inv(c.T_cam_world)
        return np.einsum("ij,nj->ni", c.T_cam_world[0], Twc[:, :, 3])[:, :3]

    cp, cg = centres_in_cam0(pred), centres_in_cam0(gt)
    ng, npd = np.linalg.norm(cg, axis=1), np.linalg.norm(cp, axis=1)
    moved = ng > 1e-3 * max(ng.max(), 1e-12)
    moved[0] = False
    ok = moved & (npd > 0)
    if ok.any():
        cosd = np.einsum("ij,ij->i", cp[ok], cg[ok]) / (npd[ok] * ng[ok])
        tdir = float(np.median(np.degrees(np.arccos(np.clip(cosd, -1.0, 1.0)))))
    else:
        tdir = float("nan")
    return {
        "rot_err_deg_median": float(np.median(rot[1:])) if len(rot) > 1 else 0.0,
        "rot_err_deg_max": float(rot.max()),
        "focal_err_rel": float(np.median(focal)),
        "tdir_err_deg_median": tdir,
    }
