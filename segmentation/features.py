"""Per-track feature trajectories over short windows of frames (the paper's eqs. 1-4).

A clip is cut into windows of ``window`` frames (stride ``stride``). A window holds the tracks that
are visible in its reference (middle) frame and in at least ``min_visible`` of its frames. For each
such track k and frame t of the window, ``traj[k, t]`` holds the channels listed in ``CHANNELS``:

- position and offsets Δx, in units of the image size (x / max(W, H));
- depth d and offsets Δd as log-depth relative to the window's median depth (scene-scale free),
  with the depth confidence;
- camera features: focal / image size, rotation ΔR (axis-angle) and translation Δt / median depth
  between adjacent frames, and the baseline / rotation to the reference frame;
- geometric-consistency residuals against the static solution, each as log(1 + r / 0.1% of the
  image size) and relative to the window's median residual: homography residual to the previous
  frame and to the reference frame (what explains a panning or static camera), Sampson error to
  the reference frame (epipolar geometry of the estimated cameras; meaningful under parallax),
  reprojection residual of the track's point triangulated over the window (the static-world
  hypothesis, points at infinity included), and the depth-based reprojection and depth
  inconsistency (unproject with the frame's depth, project into the reference frame);
- visibility and time relative to the reference frame.

Semantic features ``sem[k]`` are the per-frame CNN maps sampled at the track (mean over its visible
frames), projected on the window's principal components and whitened, so that they describe how a
track's appearance relates to the other tracks of the window, not absolute classes.

Nothing depends on the image size (pixel quantities are divided by max(W, H)) or on the scene
scale (depths and translations are divided by the window's median depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from recon.tracks import pixels_at_tracks
from recon.types import Cameras, Depth, Tracks

CHANNELS: tuple[str, ...] = (
    "x",
    "y",  # position / size, centred
    "dx",
    "dy",  # offset to the previous frame, in % of the image size
    "hx",
    "hy",  # offset minus the previous-frame homography's motion, in % of the image size
    "logd",
    "dlogd",
    "conf",
    "has_depth",  # log depth / median, its change, depth confidence, depth known
    "focal",
    "drx",
    "dry",
    "drz",
    "dtx",
    "dty",
    "dtz",
    "base_ref",
    "rot_ref",  # camera
    "res_h1",
    "res_h1_rel",  # homography residual to the previous frame (absolute, relative)
    "res_href",
    "res_href_rel",  # homography residual to the reference frame
    "res_samp",
    "res_samp_rel",  # Sampson error to the reference frame
    "res_tri",
    "res_tri_rel",  # reprojection residual of the triangulated point
    "res_dep",
    "res_dep_rel",
    "dep_incons",  # depth-based reprojection residual, depth inconsistency
    "vis",
    "time",
)
CHANNEL_GROUPS: dict[str, tuple[str, ...]] = {
    "position": ("x", "y", "dx", "dy", "hx", "hy", "vis", "time"),
    "depth": ("logd", "dlogd", "conf", "has_depth"),
    "camera": ("focal", "drx", "dry", "drz", "dtx", "dty", "dtz", "base_ref", "rot_ref"),
    "geometry": (
        "res_h1",
        "res_h1_rel",
        "res_href",
        "res_href_rel",
        "res_samp",
        "res_samp_rel",
        "res_tri",
        "res_tri_rel",
        "res_dep",
        "res_dep_rel",
        "dep_incons",
    ),
}
CH = {name: i for i, name in enumerate(CHANNELS)}


@dataclass
class FeatureConfig:
    window: int = 10  # frames per window (paper: N = 10)
    stride: int = 5  # first frames of consecutive windows differ by this
    min_visible: int = 3  # a track joins a window when visible in this many of its frames
    sem_components: int = 16  # principal components kept of the semantic features
    residual_unit: float = 0.001  # residuals are expressed in units of this share of max(W, H)
    ransac_share: float = 0.003  # homography RANSAC threshold as a share of max(W, H)
    sem_stride: int = 8  # stride of the semantic maps computed for features
    max_tracks: int = (
        3000  # at most this many tracks per window, spread evenly over the reference frame
    )


@dataclass
class WindowFeatures:
    frames: np.ndarray  # [T] frame indices of the window
    ref: int  # position of the reference frame inside the window
    track_ids: np.ndarray  # [K] indices into Tracks' second axis
    xy: np.ndarray  # [K, T, 2] float32 pixel positions
    visible: np.ndarray  # [K, T] bool
    traj: np.ndarray  # [K, T, C] float32, channels CHANNELS
    sem: np.ndarray  # [K, S] float32 whitened semantic components

    def __len__(self) -> int:
        return len(self.track_ids)


def window_starts(n: int, window: int, stride: int) -> list[int]:
    """First frames of the windows covering n frames; the last window ends at frame n."""
    if n <= window:
        return [0]
    starts = list(range(0, n - window + 1, stride))
    if starts[-1] + window < n:
        starts.append(n - window)
    return starts


# ----------------------------------------------------------------------------- geometry helpers


def _spread(xy: np.ndarray, ids: np.ndarray, count: int, width: int, height: int) -> np.ndarray:
    """About ``count`` of the tracks ``ids`` (positions xy [K, 2]), one per cell of an even grid."""
    cell = np.sqrt(width * height / count)
    for _ in range(8):
        cx = np.floor(xy[:, 0] / cell).astype(np.int64)
        cy = np.floor(xy[:, 1] / cell).astype(np.int64)
        key = cy * (int(width / cell) + 2) + cx
        # the track nearest to its cell centre represents the cell
        d = (xy[:, 0] / cell - cx - 0.5) ** 2 + (xy[:, 1] / cell - cy - 0.5) ** 2
        order = np.lexsort((d, key))
        first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
        if len(first) <= count:
            return np.sort(ids[first])
        cell *= 1.05
    return np.sort(ids[first[:count]])


def _fit_homographies(src: np.ndarray, dst: np.ndarray, ok: np.ndarray, thr: float) -> np.ndarray:
    """src, dst [P, K, 2], ok [P, K] -> homographies [P, 3, 3] mapping src to dst (NaN when
    unfit)."""
    out = np.full((len(src), 3, 3), np.nan)
    for p in range(len(src)):
        m = ok[p]
        if m.sum() < 8:
            continue
        H, _ = cv2.findHomography(
            src[p, m].astype(np.float64),
            dst[p, m].astype(np.float64),
            cv2.RANSAC,
            thr,
            maxIters=1000,
            confidence=0.995,
        )
        if H is not None:
            out[p] = H
    return out


def _apply_h(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """H [P, 3, 3], x [P, K, 2] -> [P, K, 2]."""
    xh = np.concatenate([x, np.ones_like(x[..., :1])], -1)
    y = np.einsum("pij,pkj->pki", H, xh)
    return y[..., :2] / np.where(np.abs(y[..., 2:]) < 1e-12, 1e-12, y[..., 2:])


def _axis_angle(R: np.ndarray) -> np.ndarray:
    """R [..., 3, 3] -> axis-angle [..., 3]."""
    out = np.zeros(R.shape[:-2] + (3,))
    for idx in np.ndindex(R.shape[:-2]):
        out[idx] = cv2.Rodrigues(np.ascontiguousarray(R[idx], dtype=np.float64))[0].ravel()
    return out


def _skew(t: np.ndarray) -> np.ndarray:
    z = np.zeros(t.shape[:-1])
    return np.stack(
        [
            np.stack([z, -t[..., 2], t[..., 1]], -1),
            np.stack([t[..., 2], z, -t[..., 0]], -1),
            np.stack([-t[..., 1], t[..., 0], z], -1),
        ],
        -2,
    )


def _sample_maps(maps: np.ndarray, xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear sample of maps [T, C, h, w] covering a width x height image at xy [T, K, 2] ->
    [T, K, C]."""
    grid = torch.from_numpy(
        np.stack([xy[..., 0] / width * 2 - 1, xy[..., 1] / height * 2 - 1], -1)
    ).float()
    out = F.grid_sample(
        torch.from_numpy(np.ascontiguousarray(maps)).float(),
        grid[:, :, None],
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return out[..., 0].permute(0, 2, 1).numpy()


def _sample_depth(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Nearest depth of [T, H, W] maps at xy [T, K, 2] -> [T, K] (0 = unknown)."""
    t, h, w = depth.shape
    u, v = pixels_at_tracks(xy, w, h)
    return depth[np.arange(t)[:, None], v, u]


def _log_res(r: np.ndarray, unit: float) -> np.ndarray:
    return np.log1p(np.maximum(r, 0.0) / unit)


def _relative(r: np.ndarray, ok: np.ndarray, unit: float) -> np.ndarray:
    """r, ok [T, K] -> log(1 + r / median over the frame's valid tracks), the median at least
    unit / 2."""
    out = np.zeros_like(r)
    for t in range(len(r)):
        if ok[t].sum() >= 4:
            med = float(np.median(r[t, ok[t]]))
            out[t] = np.log1p(r[t] / max(med, 0.5 * unit))
    return out * ok


def _triangulate_residual(xn: np.ndarray, ok: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Reprojection residual (normalised camera units) of each track's best static point.

    xn [T, K, 2] normalised coordinates, ok [T, K], T [T, 4, 4] cam_from_world. Both a finite point
    (DLT) and a point at infinity are fitted; the smaller residual is returned, [T, K].
    """
    nt, k = ok.shape
    R, t = T[:, :3, :3], T[:, :3, 3]
    P = np.concatenate([R, t[..., None]], -1)  # [T, 3, 4]
    # rows: x * P3 - P1, y * P3 - P2, per frame and track
    r1 = xn[..., 0:1] * P[:, None, 2] - P[:, None, 0]  # [T, K, 4]
    r2 = xn[..., 1:2] * P[:, None, 2] - P[:, None, 1]
    A = np.stack([r1, r2], 1) * ok[:, None, :, None]  # [T, 2, K, 4]
    A = A.transpose(2, 0, 1, 3).reshape(k, 2 * nt, 4)
    scale = np.linalg.norm(A, axis=-1, keepdims=True).mean(1, keepdims=True) + 1e-12

    def project(Xh: np.ndarray) -> np.ndarray:  # Xh [K, 4] -> residual [T, K]
        y = np.einsum("tij,kj->tki", P, Xh)
        z = y[..., 2]
        good = z > 1e-9 * np.abs(y).max(-1)
        proj = y[..., :2] / np.where(good, z, 1.0)[..., None]
        res = np.linalg.norm(proj - xn, axis=-1)
        return np.where(good, res, 1e3)

    # finite point
    # reduced SVDs: the same V bit for bit, without U [K, 2T, 2T]
    _, _, vt = np.linalg.svd(A / scale, full_matrices=False)
    res_fin = project(vt[:, -1] * np.sign(vt[:, -1, 3:4] + 1e-30))
    # point at infinity (direction only): 3 columns
    _, _, vt3 = np.linalg.svd(A[..., :3] / scale, full_matrices=False)
    d = vt3[:, -1]
    # choose the sign that puts the direction in front of the cameras
    front = np.einsum("tij,kj->tki", R, d)[..., 2]  # [T, K] depth of the direction in each camera
    sgn = np.sign((front * ok).sum(0) + 1e-30)
    res_inf = project(np.concatenate([d * sgn[:, None], np.zeros((k, 1))], -1))
    return np.minimum(res_fin, res_inf)


# ----------------------------------------------------------------------------- features


def _check_inputs(
    tracks: Tracks, cameras: Cameras, depth: Depth | None, sem_maps: np.ndarray | None
) -> None:
    n, k = tracks.visible.shape
    if tracks.xy.shape != (n, k, 2):
        raise ValueError(
            f"Tracks.xy {tracks.xy.shape} must be [N, K, 2] matching visible {tracks.visible.shape}"
        )
    if len(cameras) != n:
        raise ValueError(f"{len(cameras)} cameras for {n} frames of tracks")
    if depth is not None and (
        depth.depth.shape[0] != n or depth.depth.shape != depth.confidence.shape
    ):
        raise ValueError(
            f"Depth {depth.depth.shape} / confidence {depth.confidence.shape} must be [N={n}, H, W]"
        )
    if sem_maps is not None and (sem_maps.ndim != 4 or len(sem_maps) != n):
        raise ValueError(f"semantic maps {sem_maps.shape} must be [N={n}, C, h, w]")


@dataclass
class _Window:
    """The arrays that the channel groups of one window share, and the feature array they fill."""

    xy: np.ndarray  # [T, K, 2] float64 positions (invisible ones set to the reference position)
    vis: np.ndarray  # [T, K] bool
    ref: int  # the reference frame's position in the window
    width: int
    height: int
    unit: float  # residual unit, pixels
    feats: np.ndarray  # [T, K, C] float32, channels CHANNELS

    @property
    def size(self) -> float:
        return float(max(self.width, self.height))

    def put(self, name: str, value: np.ndarray) -> None:
        self.feats[..., CH[name]] = value


def _select_tracks(
    tracks: Tracks, frames: np.ndarray, ref: int, cfg: FeatureConfig, width: int, height: int
) -> np.ndarray:
    """The tracks of a window: visible in its reference frame and in ``min_visible`` of its
    frames, at most ``max_tracks`` of them spread over the reference frame."""
    vis_all = tracks.visible[frames]  # [T, K_all]
    keep = vis_all[ref] & (vis_all.sum(0) >= min(cfg.min_visible, len(frames)))
    ids = np.flatnonzero(keep)
    if len(ids) > cfg.max_tracks > 0:
        ids = _spread(tracks.xy[frames[ref], ids], ids, cfg.max_tracks, width, height)
    return ids


def _position_channels(w: _Window, window: int) -> np.ndarray:
    """Position, offset to the previous frame, visibility and time; returns prev_ok [T, K]
    (visible in the frame and the one before)."""
    xy, vis, size = w.xy, w.vis, w.size
    nt, k = vis.shape
    prev_ok = np.zeros_like(vis)
    prev_ok[1:] = vis[1:] & vis[:-1]
    dxy = np.zeros_like(xy)
    dxy[1:] = xy[1:] - xy[:-1]
    w.put("x", (xy[..., 0] - w.width / 2) / size * vis)
    w.put("y", (xy[..., 1] - w.height / 2) / size * vis)
    w.put("dx", dxy[..., 0] / (0.01 * size) * prev_ok)
    w.put("dy", dxy[..., 1] / (0.01 * size) * prev_ok)
    w.put("vis", vis.astype(np.float32))
    w.put("time", np.broadcast_to(((np.arange(nt) - w.ref) / max(window, 1))[:, None], (nt, k)))
    return prev_ok


def _homography_channels(w: _Window, prev_ok: np.ndarray, ransac_share: float) -> np.ndarray:
    """Residuals against the homographies previous frame -> t and reference -> t (what explains
    a panning or still camera); returns ref_ok [T, K] (visible in the frame and the reference)."""
    xy, vis, ref, size, unit = w.xy, w.vis, w.ref, w.size, w.unit
    nt = len(xy)
    thr = ransac_share * size
    H1 = _fit_homographies(xy[:-1], xy[1:], prev_ok[1:], thr)  # [T-1]
    pred1 = np.zeros_like(xy)
    h1_ok = prev_ok.copy()
    if nt > 1:
        fit = ~np.isnan(H1[:, 0, 0])
        pred1[1:] = _apply_h(np.nan_to_num(H1), xy[:-1])
        h1_ok[1:] &= fit[:, None]
    r1vec = np.where(h1_ok[..., None], xy - pred1, 0.0)
    w.put("hx", r1vec[..., 0] / (0.01 * size))
    w.put("hy", r1vec[..., 1] / (0.01 * size))
    r1 = np.linalg.norm(r1vec, axis=-1)
    w.put("res_h1", _log_res(r1, unit) * h1_ok)
    w.put("res_h1_rel", _relative(r1, h1_ok, unit))
    ref_ok = vis & vis[ref][None]
    src = np.broadcast_to(xy[ref], xy.shape)
    Hr = _fit_homographies(src, xy, ref_ok, thr)
    fitr = ~np.isnan(Hr[:, 0, 0])
    href_ok = ref_ok & fitr[:, None]
    href_ok[ref] = False
    rr = np.linalg.norm(xy - _apply_h(np.nan_to_num(Hr), src), axis=-1) * href_ok
    w.put("res_href", _log_res(rr, unit) * href_ok)
    w.put("res_href_rel", _relative(rr, href_ok, unit))
    return ref_ok


def _scene_scale(d_trk: np.ndarray, has_d: np.ndarray, T_t_ref: np.ndarray) -> float:
    """The window's scene scale: the median depth of its tracks, else ten times its largest
    baseline to the reference camera."""
    if has_d.sum() >= 4:
        scale = float(np.median(d_trk[has_d]))
    else:
        base = np.linalg.norm(T_t_ref[:, :3, 3], axis=-1)
        scale = float(max(base.max(), 1e-9)) * 10.0
    return max(scale, 1e-12)


def _camera_channels(
    w: _Window, focal: np.ndarray, Tcw: np.ndarray, T_t_ref: np.ndarray, scale: float
) -> np.ndarray:
    """Focal length, motion between adjacent cameras, baseline and rotation to the reference
    camera; returns the baselines to the reference [T] in units of the scene scale."""
    nt, k = w.vis.shape
    w.put("focal", np.broadcast_to(np.log(focal / w.size)[:, None], (nt, k)))
    if nt > 1:
        T_rel_prev = np.einsum("tij,tjk->tik", Tcw[1:], np.linalg.inv(Tcw[:-1]))
        dR = np.zeros((nt, 3))
        dt = np.zeros((nt, 3))
        dR[1:] = _axis_angle(T_rel_prev[:, :3, :3])
        dt[1:] = T_rel_prev[:, :3, 3] / scale
        for i, name in enumerate(("drx", "dry", "drz")):
            w.put(name, np.broadcast_to(10.0 * dR[:, i : i + 1], (nt, k)))
        for i, name in enumerate(("dtx", "dty", "dtz")):
            w.put(name, np.broadcast_to(10.0 * dt[:, i : i + 1], (nt, k)))
    base_ref = np.linalg.norm(T_t_ref[:, :3, 3], axis=-1) / scale
    rot_ref = np.linalg.norm(_axis_angle(T_t_ref[:, :3, :3]), axis=-1)
    w.put("base_ref", np.broadcast_to(np.log1p(100.0 * base_ref)[:, None], (nt, k)))
    w.put("rot_ref", np.broadcast_to(10.0 * rot_ref[:, None], (nt, k)))
    return base_ref


def _depth_channels(
    w: _Window, d_trk: np.ndarray, conf: np.ndarray, has_d: np.ndarray, scale: float
) -> None:
    """Log depth relative to the scene scale, its change, the confidence, whether it is known."""
    logd = np.where(has_d, np.log(np.maximum(d_trk, 1e-12) / scale), 0.0)
    w.put("logd", logd)
    dlogd = np.zeros_like(logd)
    both = np.zeros_like(has_d)
    both[1:] = has_d[1:] & has_d[:-1]
    dlogd[1:] = logd[1:] - logd[:-1]
    w.put("dlogd", 10.0 * dlogd * both)
    w.put("conf", conf)
    w.put("has_depth", has_d.astype(np.float32))


def _sampson_channels(
    w: _Window,
    Kinv: np.ndarray,
    xh: np.ndarray,
    T_t_ref: np.ndarray,
    scale: float,
    ref_ok: np.ndarray,
    base_ref: np.ndarray,
) -> None:
    """Sampson error to the reference frame, x_t^T F x_ref with F from the relative pose
    (meaningful under parallax: frames with no baseline are left out)."""
    xy, ref, unit = w.xy, w.ref, w.unit
    k = xy.shape[1]
    R_tr, t_tr = T_t_ref[:, :3, :3], T_t_ref[:, :3, 3]
    E = np.einsum("tij,tjk->tik", _skew(t_tr / scale), R_tr)
    Fm = np.einsum("tji,tjk,kl->til", Kinv, E, Kinv[ref])  # K_t^-T E K_ref^-1
    x1 = np.concatenate([xy[ref], np.ones((k, 1))], -1)  # [K, 3]
    Fx1 = np.einsum("tij,kj->tki", Fm, x1)  # [T, K, 3]
    Ftx2 = np.einsum("tji,tkj->tki", Fm, xh)  # F^T x_t
    num = np.einsum("tki,tki->tk", xh, Fx1) ** 2
    den = Fx1[..., 0] ** 2 + Fx1[..., 1] ** 2 + Ftx2[..., 0] ** 2 + Ftx2[..., 1] ** 2
    samp = np.sqrt(num / np.maximum(den, 1e-30))
    samp_ok = ref_ok & (base_ref > 1e-4)[:, None]
    samp_ok[ref] = False
    samp = samp * samp_ok
    w.put("res_samp", _log_res(samp, unit) * samp_ok)
    w.put("res_samp_rel", _relative(samp, samp_ok, unit))


def _triangulation_channels(
    w: _Window, xn: np.ndarray, Tcw: np.ndarray, focal: np.ndarray, scale: float
) -> None:
    """Reprojection residual (pixels) of the track's point triangulated over the window."""
    vis, size, unit = w.vis, w.size, w.unit
    Tn = Tcw.copy()
    Tn[:, :3, 3] /= scale
    tri = _triangulate_residual(xn, vis, Tn) * focal[:, None]
    tri = np.minimum(tri, 10.0 * size) * vis
    w.put("res_tri", _log_res(tri, unit) * vis)
    w.put("res_tri_rel", _relative(tri, vis, unit))


def _depth_reprojection_channels(
    w: _Window,
    xn3: np.ndarray,
    d_trk: np.ndarray,
    has_d: np.ndarray,
    K_ref: np.ndarray,
    T_t_ref: np.ndarray,
    scale: float,
) -> None:
    """Unproject with the frame's depth, project into the reference frame: the residual there,
    and the inconsistency with the reference frame's depth."""
    xy, vis, ref, size, unit = w.xy, w.vis, w.ref, w.size, w.unit
    X_cam = xn3 / xn3[..., 2:] * (d_trk / scale)[..., None]  # [T, K, 3] in camera t
    T_ref_t = np.linalg.inv(T_t_ref)  # camera t -> ref camera
    T_ref_t[:, :3, 3] /= scale
    X_ref = np.einsum("tij,tkj->tki", T_ref_t[:, :3, :3], X_cam) + T_ref_t[:, None, :3, 3]
    z = X_ref[..., 2]
    front = z > 1e-6
    proj = np.einsum("ij,tkj->tki", K_ref, X_ref / np.where(front, z, 1.0)[..., None])[..., :2]
    dep_ok = has_d & has_d[ref][None] & vis & front
    dep_ok[ref] = False
    rd = np.linalg.norm(proj - xy[ref][None], axis=-1)
    rd = np.minimum(rd, 10.0 * size) * dep_ok
    w.put("res_dep", _log_res(rd, unit) * dep_ok)
    w.put("res_dep_rel", _relative(rd, dep_ok, unit))
    d_ref = d_trk[ref][None] / scale
    incons = np.abs(z - d_ref) / np.maximum(d_ref, 1e-9)
    w.put("dep_incons", np.log1p(10.0 * np.minimum(incons, 100.0)) * dep_ok)


def window_features(
    tracks: Tracks,
    cameras: Cameras,
    depth: Depth | None,
    sem_maps: np.ndarray | None,  # [N, C, h, w] covering the image, or None
    start: int,
    cfg: FeatureConfig | None = None,
) -> WindowFeatures:
    """Feature trajectories of the window of frames [start, start + cfg.window) (clipped to
    the clip)."""
    cfg = cfg or FeatureConfig()
    _check_inputs(tracks, cameras, depth, sem_maps)
    n = len(tracks.xy)
    frames = np.arange(start, min(n, start + cfg.window))
    nt = len(frames)
    ref = nt // 2
    W, H = cameras.width, cameras.height
    ids = _select_tracks(tracks, frames, ref, cfg, W, H)
    xy = tracks.xy[frames][:, ids].astype(np.float64)  # [T, K, 2]
    vis = tracks.visible[frames][:, ids]
    k = len(ids)
    feats = np.zeros((nt, k, len(CHANNELS)), np.float32)
    if k == 0:
        xy32 = xy.transpose(1, 0, 2).astype(np.float32)
        sem = np.zeros((0, cfg.sem_components), np.float32)
        return WindowFeatures(frames, ref, ids, xy32, vis.T, feats.transpose(1, 0, 2), sem)
    # invisible positions are never used; keep them finite
    xy = np.where(vis[..., None], xy, xy[ref][None])
    w = _Window(xy, vis, ref, W, H, cfg.residual_unit * float(max(W, H)), feats)
    prev_ok = _position_channels(w, cfg.window)
    ref_ok = _homography_channels(w, prev_ok, cfg.ransac_share)

    Kmat = cameras.K[frames]
    Tcw = cameras.T_cam_world[frames]
    focal = 0.5 * (Kmat[:, 0, 0] + Kmat[:, 1, 1])
    d_trk = np.zeros((nt, k))
    conf = np.zeros((nt, k))
    if depth is not None:
        d_trk = _sample_depth(depth.depth[frames], xy).astype(np.float64) * vis
        conf = _sample_depth(depth.confidence[frames], xy).astype(np.float64) * vis
    has_d = d_trk > 0
    T_t_ref = np.einsum("tij,jk->tik", Tcw, np.linalg.inv(Tcw[ref]))  # ref camera -> camera t
    scale = _scene_scale(d_trk, has_d, T_t_ref)
    base_ref = _camera_channels(w, focal, Tcw, T_t_ref, scale)
    _depth_channels(w, d_trk, conf, has_d, scale)

    # normalised camera coordinates
    Kinv = np.linalg.inv(Kmat)
    xh = np.concatenate([xy, np.ones_like(xy[..., :1])], -1)
    xn3 = np.einsum("tij,tkj->tki", Kinv, xh)
    xn = xn3[..., :2] / xn3[..., 2:]
    _sampson_channels(w, Kinv, xh, T_t_ref, scale, ref_ok, base_ref)
    _triangulation_channels(w, xn, Tcw, focal, scale)
    if depth is not None:
        _depth_reprojection_channels(w, xn3, d_trk, has_d, Kmat[ref], T_t_ref, scale)

    traj = feats.transpose(1, 0, 2).copy()  # [K, T, C]
    traj[~vis.T] = 0.0
    traj[..., CH["time"]] = feats[..., CH["time"]].T  # time is known for every frame
    maps = sem_maps[frames] if sem_maps is not None else None
    sem = _semantic(maps, xy, vis, W, H, cfg.sem_components)
    xy32 = xy.transpose(1, 0, 2).astype(np.float32)
    traj = np.nan_to_num(traj).astype(np.float32)
    return WindowFeatures(frames, ref, ids, xy32, vis.T.copy(), traj, sem)


def _semantic(
    maps: np.ndarray | None, xy: np.ndarray, vis: np.ndarray, W: int, H: int, comps: int
) -> np.ndarray:
    """Whitened principal components [K, comps] of the tracks' mean semantic features."""
    k = xy.shape[1]
    out = np.zeros((k, comps), np.float32)
    if maps is None or k < 2:
        return out
    s = _sample_maps(maps, xy, W, H)  # [T, K, C]
    w = vis[..., None].astype(np.float32)
    mean = (s * w).sum(0) / np.maximum(w.sum(0), 1.0)  # [K, C]
    mean = (mean - mean.mean(0, keepdims=True)).astype(np.float64)
    # principal axes from the C x C covariance (cheaper than an SVD of the K x C matrix)
    evals, evecs = np.linalg.eigh(mean.T @ mean / k)
    order = np.argsort(evals)[::-1]
    m = min(comps, len(evals))
    evals, evecs = evals[order[:m]], evecs[:, order[:m]]
    good = evals > 1e-10 * max(float(evals[0]), 1e-30)
    scores = (mean @ evecs) / np.sqrt(np.where(good, evals, 1.0))  # unit variance per component
    # a deterministic sign: the largest-magnitude score of each component is positive
    sign = np.sign(scores[np.abs(scores).argmax(0), np.arange(m)])
    out[:, :m] = scores * np.where(sign == 0, 1, sign) * good
    return out


def video_features(
    tracks: Tracks,
    cameras: Cameras,
    depth: Depth | None,
    sem_maps: np.ndarray | None,
    cfg: FeatureConfig | None = None,
) -> list[WindowFeatures]:
    """Features of every window of the clip (see :func:`window_starts`)."""
    cfg = cfg or FeatureConfig()
    n = len(tracks.xy)
    return [
        window_features(tracks, cameras, depth, sem_maps, s, cfg)
        for s in window_starts(n, cfg.window, cfg.stride)
    ]
