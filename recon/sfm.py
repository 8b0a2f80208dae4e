"""Cameras (shared intrinsics + a pose per frame) from a video in which things move.

    cameras, points = estimate_cameras(video, CameraConfig(), masks=None, workdir=None)

Default backend: COLMAP through pycolmap on the CPU. SIFT features are extracted once (dynamic
pixels masked out when masks are known), matched sequentially, then mapping paths are tried in
order until one passes the acceptance checks:

1. ``incremental``  incremental mapping, one shared camera with free focal length (a few seeds:
   the mapper is randomised and sometimes fails on a clip it usually solves);
2. ``fixed_focal``  the same with the focal length fixed (``fixed_focal`` px, else the focal
   length that makes the fundamental matrices of the verified image pairs closest to essential
   matrices, else 1.2 max(W, H)), released in a final adjustment only when the data clearly
   prefer another value: rescues pure pans, on which self-calibration runs away, without
   forcing a wrong focal length on wide-angle clips;
3. ``global``       global mapping (GLOMAP, bundled as ``pycolmap.global_mapping``);
4. ``rotation_only`` a rotation-only model (``recon.rotation_model``) for static cameras and pure
   pans: rotations from homographies, a focal length from them when the pan is wide enough, and
   sparse points on a far shell. Always produces a pose for every frame.

Acceptance checks (``CameraConfig``): enough frames registered, enough points, mean reprojection
error, a plausible focal length and radial distortion, and **static consistency**
(``recon.pose_checks``): the poses must explain the motion of the static background (static pixels
when masks are known, else the image border), which catches a reconstruction of a followed moving
object that registers every frame. A camera that does not move at all, or that only rotates (a
rotation fitted to the static or border matches explains nearly all of them, sub-pixel), goes
straight to ``rotation_only``. When no path passes, the first model that failed only the point
count (at least ``min_points_fallback`` points: a small image has few features) is used before the
rotation-only fallback, with a warning in ``Cameras.info``.

Given the dense tracks (``estimate_cameras(..., tracks=)``), when no model failed only the point
count, the paths in ``track_paths`` are tried once more before the rotation-only fallback, with a
subsample of the tracks as COLMAP's keypoints and matches instead of SIFT (``tracks_fixed_focal``
etc.): low-texture or small footage gives a few hundred SIFT features per frame, too few for any
path, while the flow-based tracks cover the image. A track path's model must pass one more check:
its poses must explain nearly as much of the tracks as fundamental matrices fitted to them
(``recon.pose_checks.track_support``, ``track_path_max_gap``).

The accepted model is re-adjusted as a pinhole camera (radial distortion set to 0: downstream
stages use ``K`` only), unregistered frames get interpolated poses, and the world frame is the
first camera with the median point depth scaled to 1. Given the dense tracks, the poses of a
structure-from-motion path are then refined on them (``recon.track_ba``: a robust bundle
adjustment over far more points than the SIFT matches), and the sparse points become the refined
track points. ``Cameras.info`` records the path taken, why, every attempt with its checks, and
which frames were interpolated.

Other backends (e.g. a learned pose/depth model) plug in through ``register_backend``.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2  # load OpenCV before pycolmap: the other order breaks cv2's PNG writer (zlib clash)
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from recon.colmap_io import points_from_reconstruction
from recon.morphology import dilate_masks
from recon.pose_checks import (
    StaticCheckConfig,
    border_band,
    flow_matches,
    min_scene_depth,
    static_consistency,
    track_support_of,
)
from recon.rotation_model import RotationModelConfig, far_shell_points, fit_rotation_model
from recon.track_ba import TrackBAConfig, refine_with_tracks
from recon.tracks import masks_at_tracks
from recon.types import Cameras, SparsePoints, Tracks, Video

PATHS = ("incremental", "fixed_focal", "global", "rotation_only")
COLMAP_PATHS = ("incremental", "fixed_focal", "global")
# the COLMAP paths run on the dense tracks instead of SIFT matches (CameraConfig.track_paths)
TRACK_PATHS = tuple(f"tracks_{p}" for p in COLMAP_PATHS)
SFM_PATHS = COLMAP_PATHS + TRACK_PATHS  # the paths that triangulate points


@dataclass
class CameraConfig:
    backend: str = "colmap"  # a name registered with register_backend
    paths: tuple[str, ...] = PATHS  # mapping paths tried in order (subset of PATHS)
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP model of the shared camera while mapping
    fixed_focal: float = 0.0  # known focal length in pixels (0 = estimate it; see fixed_focal path)
    release_focal_gain: float = 0.1  # fixed_focal: free the focal when that cuts the error 10%
    focal_min_pairs: int = 10  # general image pairs needed to estimate the focal from F matrices
    focal_min_inliers: int = 30
    focal_min_agreement: float = 0.5  # fraction of F pairs that must agree with the estimate
    max_features: int = 4096  # SIFT features per image
    sift_peak_threshold: float = 0.0067  # SIFT contrast threshold (COLMAP's default is 0.0067)
    min_features: int = 500  # median SIFT features per image below which ...
    sift_low_peak_threshold: float = 0.0015  # ... features are extracted again with this threshold
    overlap: int = 10  # sequential matching: each frame is matched with this many next frames
    mask_dilate_px: int = 3  # grow dynamic masks by this much before masking features
    incremental_seeds: int = 2  # incremental mapping attempts (different random seeds)
    # COLMAP paths tried again on the dense tracks (when given) if no SIFT path passes and none
    # failed only the point count, before the rotation-only fallback; () = never. Each takes
    # 14-71 CPU-s on 24 frames of 320x180 (demo seeds 4 and 6)
    track_paths: tuple[str, ...] = ("fixed_focal",)
    track_keypoints: int = 3000  # tracks (seen in 3+ frames) drawn as keypoints for those paths
    # a track path's model must also explain the tracks nearly as well as fundamental matrices
    # fitted to them: a share of the tracks (track_support) at most this much lower. On random
    # clips with half the pixels moving, models that passed the other checks with rotations
    # 20 deg off fell 0.6-0.7 short; demo seeds 4 and 6, 0.05 and 0.09
    track_path_max_gap: float = 0.2
    seed: int = 0
    num_threads: int = 1  # COLMAP threads: 1 gives the same cameras on every run (-1 = all cores, faster, not repeatable)
    pinhole: bool = True  # re-adjust the accepted model with zero distortion (K-only cameras)
    # acceptance checks
    min_registered_frac: float = 0.9
    min_points: int = 1000
    # when no path passes every check, the first model that failed only the point count and has
    # at least this many points is used: better than the rotation-only model's lack of parallax
    min_points_fallback: int = 200
    max_reproj_px: float = 1.0
    f_over_w_range: tuple[float, float] = (0.3, 3.0)
    max_abs_k1: float = 1.0
    static_check: bool = True
    min_static_frac: float = 0.6  # static consistency needed to accept a model
    static: StaticCheckConfig = field(default_factory=StaticCheckConfig)
    still_camera_px: float = 0.5  # median motion below which the camera counts as not moving
    pan_min_inlier_frac: float = 0.9  # a rotation explaining this many matches ...
    pan_max_residual_px: float = 0.5  # ... this well makes the clip a pure pan (rotation_only)
    rotation: RotationModelConfig = field(default_factory=RotationModelConfig)
    track_ba: TrackBAConfig = field(default_factory=TrackBAConfig)  # refinement on the dense tracks
    verbose: bool = False  # let COLMAP print its log


class CameraBackend(Protocol):
    """Anything that turns a video into cameras + sparse points. A backend with a ``tracks``
    attribute gets the video's dense tracks there (or None) before ``estimate`` is called."""

    def estimate(
        self,
        video: Video,
        cfg: CameraConfig,
        *,
        masks: np.ndarray | None,
        workdir: Path,
        progress: bool,
    ) -> tuple[Cameras, SparsePoints]: ...


_BACKENDS: dict[str, Callable[[], CameraBackend]] = {}


def register_backend(name: str, factory: Callable[[], CameraBackend]) -> None:
    """Make ``CameraConfig(backend=name)`` use ``factory()``."""
    _BACKENDS[name] = factory


def estimate_cameras(
    video: Video,
    cfg: CameraConfig | None = None,
    *,
    masks: np.ndarray | None = None,  # [N, H, W] bool, True = dynamic (GT or a previous pass)
    workdir: str | Path | None = None,  # keeps COLMAP's database and models when given
    progress: bool = False,
    tracks: Tracks | None = None,  # dense tracks of the video: refine the SfM poses on them
) -> tuple[Cameras, SparsePoints]:
    """Cameras for every frame of ``video`` (at its resolution) and sparse static points.

    With ``tracks`` (and ``cfg.track_ba.enabled``), the poses of a structure-from-motion path are
    refined on the tracks (``recon.track_ba``); the rotation-only path is left as it is."""
    cfg = cfg or CameraConfig()
    n = len(video)
    if n < 2:
        raise ValueError(f"estimate_cameras: need at least 2 frames, got {n}")
    if masks is not None:
        masks = np.asarray(masks, dtype=bool)
        if masks.shape != video.frames.shape[:3]:
            raise ValueError(
                f"estimate_cameras: masks {masks.shape} must match frames {video.frames.shape[:3]}"
            )
    unknown = [p for p in cfg.paths if p not in PATHS]
    if unknown or not cfg.paths:
        raise ValueError(f"CameraConfig.paths: unknown {unknown}; choose from {list(PATHS)}")
    unknown = [p for p in cfg.track_paths if p not in COLMAP_PATHS]
    if unknown:
        raise ValueError(f"CameraConfig.track_paths: unknown {unknown}; choose from {list(COLMAP_PATHS)}")
    if cfg.backend not in _BACKENDS:
        raise ValueError(
            f"CameraConfig.backend {cfg.backend!r} is not registered; available: {sorted(_BACKENDS)}"
        )
    backend = _BACKENDS[cfg.backend]()
    if hasattr(backend, "tracks"):
        backend.tracks = tracks
    t0 = time.process_time()
    with _workdir(workdir) as wd:
        cams, pts = backend.estimate(video, cfg, masks=masks, workdir=wd, progress=progress)
    if len(cams) != n or (cams.width, cams.height) != (video.width, video.height):
        raise RuntimeError(
            f"camera backend {cfg.backend!r} returned {len(cams)} cameras of {cams.width}x{cams.height} "
            f"for {n} frames of {video.width}x{video.height}"
        )
    if tracks is not None and cfg.track_ba.enabled and cams.info.get("path") in SFM_PATHS:
        refined, refined_pts, ba_info = refine_with_tracks(
            cams, tracks, video.frames, masks, cfg.track_ba
        )
        cams.info["track_ba"] = ba_info
        if refined_pts is not None:
            refined.info = cams.info
            cams, pts = refined, refined_pts
    cams.names = list(video.names)
    cams.info.setdefault("backend", cfg.backend)
    cams.info["cpu_s"] = time.process_time() - t0
    cams.info["masks_used"] = masks is not None
    return cams, pts


@contextlib.contextmanager
def _workdir(workdir: str | Path | None) -> Iterator[Path]:
    if workdir is not None:
        p = Path(workdir)
        p.mkdir(parents=True, exist_ok=True)
        yield p
    else:
        with tempfile.TemporaryDirectory(prefix="stillsplat-sfm-") as tmp:
            yield Path(tmp)


# ----------------------------------------------------------------------------- shared helpers


@dataclass
class Model:
    """A candidate reconstruction: poses for some frames, shared-or-per-frame K, points."""

    K: np.ndarray  # [N, 3, 3]
    T: np.ndarray  # [N, 4, 4] (identity where not registered)
    registered: np.ndarray  # [N] bool
    points: SparsePoints
    k1: float = 0.0
    reproj_px: float = float("nan")
    notes: dict[str, Any] = field(default_factory=dict)  # path-specific figures for the report


def interpolate_poses(T: np.ndarray, registered: np.ndarray) -> np.ndarray:  # [N, 4, 4]
    """Fill unregistered frames: slerp rotations and lerp camera centres between registered
    neighbours, hold the nearest registered pose at the ends."""
    idx = np.flatnonzero(registered)
    if len(idx) == 0:
        raise ValueError("interpolate_poses: no registered frame")
    out = T.copy()
    if len(idx) == len(T):
        return out
    R = T[idx, :3, :3]
    C = -np.einsum("nji,nj->ni", R, T[idx, :3, 3])  # centres
    missing = np.flatnonzero(~registered)
    if len(idx) == 1:
        out[missing] = T[idx[0]]
        return out
    slerp = Slerp(idx, Rotation.from_matrix(R))
    tq = np.clip(missing, idx[0], idx[-1])
    Rm = slerp(tq).as_matrix()
    Cm = np.stack([np.interp(tq, idx, C[:, k]) for k in range(3)], 1)
    out[missing, :3, :3] = Rm
    out[missing, :3, 3] = -np.einsum("nij,nj->ni", Rm, Cm)
    out[missing, 3] = [0, 0, 0, 1]
    return out


def normalize_gauge(
    T: np.ndarray, points: SparsePoints, rescale: bool = True
) -> tuple[np.ndarray, SparsePoints, float]:
    """World = first camera; scale (when ``rescale``) so that the median depth of the points
    (over the cameras) is 1."""
    T0_inv = np.linalg.inv(T[0])
    T_new = T @ T0_inv
    xyz = points.xyz @ T[0, :3, :3].T + T[0, :3, 3]
    scale = 1.0
    if rescale and len(xyz):
        z = np.concatenate(
            [xyz @ Ti[:3, :3].T[:, 2] + Ti[2, 3] for Ti in T_new[:: max(1, len(T) // 10)]]
        )
        z = z[z > 0]
        if z.size:
            scale = 1.0 / float(np.median(z))
    T_new[:, :3, 3] *= scale
    pts = SparsePoints(
        xyz * scale, points.rgb, points.error, points.obs_frame, points.obs_point, points.obs_xy
    )
    return T_new, pts, scale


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


def check_model(
    model: Model, video: Video, cfg: CameraConfig, masks: np.ndarray | None
) -> tuple[dict, list[str]]:
    """The acceptance checks of a candidate; returns (figures, reasons it fails)."""
    n, w = len(video), video.width
    reg = int(model.registered.sum())
    f = float(np.median(model.K[model.registered, 0, 0])) if reg else float("nan")
    figures: dict[str, Any] = {
        "registered": reg,
        "frames": n,
        "points": len(model.points),
        "reproj_px": float(model.reproj_px),
        "f_over_w": f / w,
        "k1": float(model.k1),
        **model.notes,
    }
    reasons = []
    if reg < cfg.min_registered_frac * n:
        reasons.append(f"registered {reg}/{n} frames < {cfg.min_registered_frac:.0%}")
    if len(model.points) < cfg.min_points:
        reasons.append(f"{len(model.points)} points < {cfg.min_points}")
    if not model.reproj_px < cfg.max_reproj_px:
        reasons.append(f"mean reprojection error {model.reproj_px:.2f} px >= {cfg.max_reproj_px}")
    lo, hi = cfg.f_over_w_range
    if not lo < f / w < hi:
        reasons.append(f"f/W = {f / w:.2f} outside ({lo}, {hi})")
    if not abs(model.k1) < cfg.max_abs_k1:
        reasons.append(f"|k1| = {abs(model.k1):.2f} >= {cfg.max_abs_k1}")
    if cfg.static_check and reg >= 2:  # also run on failed models: it tells what they followed
        T = interpolate_poses(model.T, model.registered)
        md = min_scene_depth(T[model.registered], model.points.xyz, cfg.static)
        sc = static_consistency(
            video.frames,
            model.K,
            T,
            min_depth=md,
            masks=masks,
            valid=model.registered,
            cfg=cfg.static,
        )
        figures["static_frac"] = sc["frac"]
        figures["static_region"] = sc["region"]
        if sc["frac"] < cfg.min_static_frac:  # nan (nothing to evaluate) passes
            reasons.append(
                f"poses explain only {sc['frac']:.0%} of the {sc['region']} pixels' motion "
                f"(< {cfg.min_static_frac:.0%}): the model probably follows a moving object"
            )
    return figures, reasons


def rotation_only_model(
    video: Video, cfg: CameraConfig, masks: np.ndarray | None, progress: bool
) -> tuple[Model, dict]:
    """All cameras at the origin, rotations and focal length from homographies, far-shell points."""
    frames = video.frames
    focal = cfg.fixed_focal or None
    R, f, info, _ = fit_rotation_model(
        frames,
        masks=masks,
        focal=focal,
        focal_prior=1.2 * max(video.width, video.height),
        cfg=cfg.rotation,
        progress=progress,
    )
    n = len(frames)
    K = np.array([[f, 0, video.width / 2], [0, f, video.height / 2], [0, 0, 1.0]])
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    xyz, rgb, of, oxy = far_shell_points(
        frames, R, K, masks=masks, radius=cfg.rotation.shell_radius, step=cfg.rotation.shell_step
    )
    pts = SparsePoints(xyz, rgb, np.zeros(len(xyz)), of, np.arange(len(xyz)), oxy)
    model = Model(
        np.tile(K, (n, 1, 1)),
        T,
        np.ones(n, bool),
        pts,
        0.0,
        info.get("median_residual_px", float("nan")),
    )
    return model, info


def finish(model: Model, video: Video, path: str, info: dict) -> tuple[Cameras, SparsePoints]:
    """Interpolate missing poses, normalise the gauge, build ``Cameras``."""
    interp = [video.names[i] for i in np.flatnonzero(~model.registered)]
    T = interpolate_poses(model.T, model.registered)
    K = model.K.copy()
    if interp:  # unregistered frames take the shared (median) intrinsics
        K[~model.registered] = np.median(model.K[model.registered], axis=0)
    # no translation on the rotation-only path: keep the far shell at its configured radius
    rescale = path != "rotation_only"
    T, pts, scale = normalize_gauge(T, model.points, rescale)
    world = "first camera" + ("; median point depth = 1" if rescale else "; cameras at the origin")
    info.update({"path": path, "interpolated": interp, "world": world})
    return Cameras(K, T, video.width, video.height, list(video.names), info), pts


# ----------------------------------------------------------------------------- COLMAP backend


@contextlib.contextmanager
def _quiet_colmap(verbose: bool) -> Iterator[None]:
    import pycolmap

    old = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 3  # failures are recorded in Cameras.info instead
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _bundle_adjust(rec, options, verbose: bool = False) -> None:
    """``pycolmap.bundle_adjustment`` logs at INFO whatever the log level (and resets it to 0):
    keep the caller's level, and send the C++ stderr to /dev/null unless ``verbose``."""
    import os
    import sys

    import pycolmap

    level = pycolmap.logging.minloglevel
    saved = None
    if not verbose:
        sys.stderr.flush()
        saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
    try:
        pycolmap.bundle_adjustment(rec, options)
    finally:
        if saved is not None:
            os.dup2(saved, 2)
            os.close(saved)
        pycolmap.logging.minloglevel = level


class ColmapBackend:
    """pycolmap on the CPU, with the fallback chain and checks of the module docstring."""

    tracks: Tracks | None = None  # dense tracks for the track paths (set by estimate_cameras)

    def estimate(
        self,
        video: Video,
        cfg: CameraConfig,
        *,
        masks: np.ndarray | None,
        workdir: Path,
        progress: bool,
    ) -> tuple[Cameras, SparsePoints]:
        from tqdm import tqdm

        attempts: list[dict] = []
        info: dict[str, Any] = {"attempts": attempts}
        bar = tqdm(total=len(cfg.paths), desc="cameras", disable=not progress, leave=False)
        motion = camera_motion_px(video.frames, masks, cfg.static.border_frac)
        info["camera_motion_px"] = motion
        colmap_paths = [p for p in cfg.paths if p != "rotation_only"]
        near = None  # (model, path, figures) of the first model that failed only the point count
        rotation = None  # (model, info, cpu seconds) of the rotation-only model, once fitted
        if motion < cfg.still_camera_px and "rotation_only" in cfg.paths:
            info["reason"] = f"the camera does not move (median image motion {motion:.2f} px)"
            colmap_paths = []
        elif "rotation_only" in cfg.paths and colmap_paths and cfg.pan_min_inlier_frac <= 1:
            # A pure pan: structure from motion has no baseline (its focal length is unobservable
            # and a wrong one makes COLMAP invent parallax), the rotation-only model is exact.
            t0 = time.process_time()
            r_model, r_info = rotation_only_model(video, cfg, masks, progress)
            rotation = (r_model, r_info, time.process_time() - t0)
            frac, res = r_info.get("inlier_frac", 0.0), r_info.get("median_residual_px", np.inf)
            info["pure_rotation_test"] = {"inlier_frac": frac, "median_residual_px": res}
            if frac >= cfg.pan_min_inlier_frac and res <= cfg.pan_max_residual_px:
                info["reason"] = (
                    f"the camera only rotates: a rotation explains {frac:.0%} of the matches "
                    f"(median residual {res:.2f} px)"
                )
                colmap_paths = []
        with _quiet_colmap(cfg.verbose):
            if colmap_paths:
                self._features(video, cfg, masks, workdir)
                info["features"] = self.feature_stats
                # start the mappings from this focal length (COLMAP's own start is the prior)
                info["focal_guess"] = self._focal_guess(workdir / "database.db", video, cfg)
            start_focal = cfg.fixed_focal or (
                info["focal_guess"]["focal_px"] if colmap_paths else 0.0
            )
            prior = 1.2 * max(video.width, video.height)

            def try_paths(paths: list[str], on_tracks: bool):
                """Map with each path (and its runs) until a model passes; its result or None.
                ``on_tracks``: on the dense tracks' database (paths named ``tracks_<path>``)."""
                nonlocal near
                db_name, prefix = ("tracks.db", "tracks_") if on_tracks else ("database.db", "")
                for base in paths:
                    path = prefix + base
                    # (seed, focal length in the database) of each run of this path
                    if base == "incremental":
                        runs = [(cfg.seed + k, start_focal) for k in range(cfg.incremental_seeds)]
                    elif (
                        base == "fixed_focal"
                        and not cfg.fixed_focal
                        and abs(start_focal / prior - 1) > 0.1
                    ):
                        runs = [(cfg.seed, start_focal), (cfg.seed, prior)]  # estimate, then prior
                    else:
                        runs = [(cfg.seed, start_focal)]
                    for seed, focal in runs:
                        t0 = time.process_time()
                        bar.set_postfix_str(path)
                        self._set_fixed_focal(workdir / db_name, focal)
                        try:
                            model = self._map(video, cfg, workdir, base, seed, db_name=db_name, label=path)
                        except RuntimeError as e:
                            attempts.append(
                                {
                                    "path": path,
                                    "seed": seed,
                                    "start_focal_px": focal,
                                    "passed": False,
                                    "reasons": [str(e)],
                                    "cpu_s": time.process_time() - t0,
                                }
                            )
                            continue
                        figures, reasons = check_model(model, video, cfg, masks)
                        if on_tracks and model.registered.sum() >= 2:
                            reasons += self._track_support_check(model, cfg, figures)
                        attempt = {
                            "path": path,
                            "seed": seed,
                            "start_focal_px": focal,
                            **figures,
                            "passed": not reasons,
                            "reasons": reasons,
                        }
                        attempt["cpu_s"] = time.process_time() - t0
                        attempts.append(attempt)
                        few_points_only = len(reasons) == 1 and len(model.points) < cfg.min_points
                        if few_points_only and len(model.points) >= cfg.min_points_fallback and near is None:
                            near = (model, path, figures)
                        if not reasons:
                            info["reason"] = "passed all checks" + (
                                "" if len(attempts) == 1 else f" after {len(attempts) - 1} failed attempt(s)"
                            )
                            info["checks"] = figures
                            return finish(model, video, path, {**info, **figures})
                    bar.update(1)
                return None

            result = try_paths(colmap_paths, on_tracks=False) if colmap_paths else None
            # after the SIFT paths, when none of them left a model short only of points (on demo
            # seeds 8 and 10 those beat the track path: 0.64 and 0.32 deg against 1.76 and 1.07)
            if result is None and near is None and colmap_paths and cfg.track_paths and self.tracks is not None:
                info["track_keypoints"] = self._track_database(video, cfg, masks, workdir)
                result = try_paths(list(cfg.track_paths), on_tracks=True)
            if result is not None:
                bar.close()
                return result
        bar.close()
        if near is not None:
            model, path, figures = near
            info["reason"] = (
                f"no path passed every check; {path} failed only the point count "
                f"({figures['points']} < {cfg.min_points}) and is used"
            )
            info["warnings"] = [f"few sparse points: {figures['points']} < {cfg.min_points}"]
            info["checks"] = figures
            return finish(model, video, path, {**info, **figures})
        if "rotation_only" not in cfg.paths:
            raise RuntimeError(
                f"no camera path passed its checks ({'; '.join(a['path'] + ': ' + ', '.join(a['reasons']) for a in attempts)}); "
                "add rotation_only to CameraConfig.paths to always get cameras"
            )
        t0 = time.process_time()
        if rotation is None:
            model, rinfo = rotation_only_model(video, cfg, masks, progress)
        else:
            model, rinfo, dt = rotation
            t0 -= dt
        figures = {
            "registered": len(video),
            "frames": len(video),
            "points": len(model.points),
            "reproj_px": rinfo.get("median_residual_px", float("nan")),
            "f_over_w": float(model.K[0, 0, 0] / video.width),
            "k1": 0.0,
            "rotation_inlier_frac": rinfo.get("inlier_frac"),
            "focal_source": rinfo.get("focal_source"),
        }
        warnings = []
        frac = rinfo.get("inlier_frac", float("nan"))
        if not frac >= cfg.min_static_frac:
            warnings.append(
                f"the rotation-only model explains only {frac:.0%} of the matches: the camera also translates "
                "and no reconstruction passed its checks; poses are approximate"
            )
        attempts.append(
            {
                "path": "rotation_only",
                **figures,
                "passed": not warnings,
                "reasons": warnings,
                "cpu_s": time.process_time() - t0,
            }
        )
        info.setdefault("reason", "no structure-from-motion path passed its checks")
        info["warnings"] = warnings
        info["reliable"] = not warnings
        info["rotation_model"] = rinfo
        info["checks"] = figures
        info["far_depth"] = (
            cfg.rotation.shell_radius
        )  # recon.depth uses it: depth is not observable
        return finish(model, video, "rotation_only", {**info, **figures})

    # --- COLMAP steps

    def _features(
        self, video: Video, cfg: CameraConfig, masks: np.ndarray | None, wd: Path
    ) -> None:
        import pycolmap

        img_dir, mask_dir, db = wd / "images", wd / "masks", wd / "database.db"
        for p in (img_dir, mask_dir):
            p.mkdir(parents=True, exist_ok=True)
        if db.exists():
            db.unlink()
        grown = None if masks is None else dilate_masks(masks, cfg.mask_dilate_px, "square")
        for i, frame in enumerate(video.frames):
            name = f"{i:05d}.png"
            cv2.imwrite(str(img_dir / name), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            if grown is not None:
                cv2.imwrite(str(mask_dir / f"{name}.png"), np.where(grown[i], 0, 255).astype(np.uint8))
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = cfg.camera_model
        if masks is not None:
            reader.mask_path = str(mask_dir)
        # Low-contrast footage gives few SIFT features at the default threshold: extract again
        # with a lower one when the median image has fewer than min_features.
        for threshold in (cfg.sift_peak_threshold, cfg.sift_low_peak_threshold):
            if db.exists():
                db.unlink()
            ext = pycolmap.FeatureExtractionOptions()
            ext.use_gpu = False
            ext.num_threads = cfg.num_threads
            ext.sift.max_num_features = cfg.max_features
            ext.sift.peak_threshold = threshold
            pycolmap.extract_features(
                str(db),
                str(img_dir),
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=ext,
                device=pycolmap.Device.cpu,
            )
            database = pycolmap.Database.open(str(db))
            try:
                counts = [
                    database.num_keypoints_for_image(im.image_id)
                    for im in database.read_all_images()
                ]
            finally:
                database.close()
            stats = {
                "peak_threshold": threshold,
                "median_features": float(np.median(counts)) if counts else 0.0,
            }
            if (
                stats["median_features"] >= cfg.min_features
                or threshold <= cfg.sift_low_peak_threshold
            ):
                break
        self.feature_stats = stats
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.overlap
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        matching.num_threads = cfg.num_threads
        pycolmap.match_sequential(
            str(db), matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
        )

    def _track_support_check(self, model: Model, cfg: CameraConfig, figures: dict) -> list[str]:
        """track_support of a model (recorded in ``figures``); the reason it fails, if it does."""
        T = interpolate_poses(model.T, model.registered)
        support = track_support_of(self.tracks.xy, self.tracks.visible, model.K, T, model.points.xyz)
        figures["track_support"] = {k: support[k] for k in ("cameras", "fundamental")}
        cam, fund = support["cameras"], support["fundamental"]
        if cam is None or fund is None or fund - cam > cfg.track_path_max_gap:
            return [
                f"the poses explain {cam} of the tracks against {fund} for fitted fundamental "
                f"matrices (gap > {cfg.track_path_max_gap})"
            ]
        return []

    def _track_database(
        self, video: Video, cfg: CameraConfig, masks: np.ndarray | None, wd: Path
    ) -> dict[str, int]:
        """``wd/tracks.db``: the SIFT database's camera and images, with a random subsample of the
        dense tracks (seen in 3+ frames, outside the grown masks when known) as the keypoints and
        the tracks seen in both frames of each sequential pair as its matches, verified by COLMAP
        as the SIFT matches are."""
        import shutil

        import pycolmap

        n = len(video)
        xy, vis = self.tracks.xy, self.tracks.visible.copy()
        if xy.shape[:2] != vis.shape or len(xy) != n:
            raise ValueError(f"tracks {xy.shape[:2]} do not match the video's {n} frames")
        if masks is not None:
            vis &= ~masks_at_tracks(dilate_masks(masks, cfg.mask_dilate_px, "square"), xy, vis)
        candidates = np.flatnonzero(vis.sum(0) >= 3)
        rng = np.random.default_rng(cfg.seed)
        keep = np.sort(rng.choice(candidates, min(cfg.track_keypoints, len(candidates)), replace=False))
        db_path = wd / "tracks.db"
        shutil.copyfile(wd / "database.db", db_path)
        index = np.full((n, len(keep)), -1, np.int64)  # keypoint index of each kept track per frame
        pairs = []
        db = pycolmap.Database.open(str(db_path))
        try:
            ids = {int(Path(im.name).stem): im.image_id for im in db.read_all_images()}
            db.clear_two_view_geometries()
            db.clear_matches()
            db.clear_descriptors()
            db.clear_keypoints()
            for i in range(n):
                seen = vis[i, keep]
                index[i, seen] = np.arange(int(seen.sum()))
                db.write_keypoints(ids[i], np.ascontiguousarray(xy[i, keep[seen]], np.float32))
            for i in range(n):
                for j in range(i + 1, min(n, i + 1 + cfg.overlap)):
                    both = (index[i] >= 0) & (index[j] >= 0)
                    if both.sum() >= 15:
                        m = np.stack([index[i, both], index[j, both]], 1).astype(np.uint32)
                        db.write_matches(ids[i], ids[j], m)
                        pairs.append(f"{i:05d}.png {j:05d}.png\n")
        finally:
            db.close()
        (wd / "track_pairs.txt").write_text("".join(pairs))
        pycolmap.verify_matches(str(db_path), str(wd / "track_pairs.txt"), pycolmap.TwoViewGeometryOptions())
        return {"tracks": len(keep), "pairs": len(pairs)}

    def _focal_guess(self, db_path: Path, video: Video, cfg: CameraConfig) -> dict[str, Any]:
        """Focal length from COLMAP's verified two-view geometries: the fundamental matrices of
        the general pairs when they dominate (a translating camera), else the homographies of
        the panoramic pairs (a rotating camera), else the prior 1.2 max(W, H)."""
        import pycolmap

        from recon.focal import focal_from_fundamentals, focal_from_homographies

        db = pycolmap.Database.open(str(db_path))
        try:
            _, geometries = db.read_two_view_geometries()
        finally:
            db.close()
        C = pycolmap.TwoViewGeometryConfiguration
        general = {int(C.CALIBRATED), int(C.UNCALIBRATED)}
        panoramic = {int(C.PANORAMIC), int(C.PLANAR_OR_PANORAMIC)}
        strong = [g for g in geometries if len(g.inlier_matches) >= cfg.focal_min_inliers]
        Fs = [g.F for g in strong if g.F is not None and int(g.config) in general]
        Hs = [g.H for g in strong if g.H is not None and int(g.config) in panoramic]
        w, h = video.width, video.height
        out: dict[str, Any] = {
            "general_pairs": len(Fs),
            "panoramic_pairs": len(Hs),
            "pairs": len(geometries),
        }
        f_F, agreement = (
            focal_from_fundamentals(Fs, w, h, cfg.rotation.focal_range)
            if len(Fs) >= cfg.focal_min_pairs
            else (float("nan"), 0.0)
        )
        out["fundamental_agreement"] = agreement
        if len(Fs) >= len(Hs) and agreement >= cfg.focal_min_agreement:
            out.update({"focal_px": f_F, "source": "fundamental matrices"})
        elif len(Hs) >= cfg.focal_min_pairs and len(Hs) > len(Fs):
            out.update(
                {
                    "focal_px": focal_from_homographies(Hs, w, h, cfg.rotation.focal_range),
                    "source": "homographies",
                }
            )
        else:
            out.update(
                {"focal_px": 1.2 * max(w, h), "source": "prior 1.2 max(W, H) (too few pairs)"}
            )
        out["f_over_w"] = out["focal_px"] / w
        return out

    def _set_fixed_focal(self, db_path: Path, focal: float) -> None:
        import pycolmap

        db = pycolmap.Database.open(str(db_path))
        try:
            for cam in db.read_all_cameras():
                params = np.array(cam.params, dtype=np.float64)
                for i in cam.focal_length_idxs():
                    params[i] = focal
                for i in cam.extra_params_idxs():
                    params[i] = 0.0
                cam.params = params
                cam.has_prior_focal_length = True
                db.update_camera(cam)
        finally:
            db.close()

    def _map(
        self,
        video: Video,
        cfg: CameraConfig,
        wd: Path,
        path: str,
        seed: int,
        *,
        db_name: str = "database.db",
        label: str | None = None,
    ) -> Model:
        """Map with one of COLMAP_PATHS on ``wd/db_name``; the model goes to ``wd/sparse_<label>_<seed>``."""
        import pycolmap

        db, img_dir = wd / db_name, wd / "images"
        label = label or path
        out = wd / f"sparse_{label}_{seed}"
        k = 1
        while out.exists():  # a path run again (another start focal length) keeps its own model
            out, k = wd / f"sparse_{label}_{seed}_{k}", k + 1
        out.mkdir(parents=True, exist_ok=True)
        fixed = path == "fixed_focal"
        if path in ("incremental", "fixed_focal"):
            opts = pycolmap.IncrementalPipelineOptions()
            opts.multiple_models = False
            opts.num_threads = cfg.num_threads
            opts.random_seed = seed
            if fixed:
                opts.ba_refine_focal_length = False
                opts.ba_refine_extra_params = False
                opts.mapper.abs_pose_refine_focal_length = False
                opts.mapper.abs_pose_refine_extra_params = False
            recs = pycolmap.incremental_mapping(str(db), str(img_dir), str(out), options=opts)
        else:
            opts = pycolmap.GlobalPipelineOptions()
            opts.multiple_models = False
            opts.num_threads = cfg.num_threads
            opts.random_seed = seed
            recs = pycolmap.global_mapping(str(db), str(img_dir), str(out), options=opts)
        if not recs:
            raise RuntimeError(f"{path} mapping produced no model")
        rec = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        cam = next(iter(rec.cameras.values()))
        extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
        k1 = extra[0] if extra else 0.0
        if (
            cfg.pinhole
            and any(abs(e) > 0 for e in extra)
            and rec.num_reg_images() >= 2
            and abs(k1) < cfg.max_abs_k1
        ):
            self._pinhole_adjust(rec, cfg.verbose)
        notes: dict[str, Any] = {}
        if (
            fixed
            and cfg.release_focal_gain > 0
            and rec.num_reg_images() >= 2
            and rec.num_points3D() >= 50
        ):
            notes = self._release_focal(rec, video.width, cfg)
            rec = notes.pop("reconstruction", rec)
        model = reconstruction_to_model(rec, len(video))
        model.k1 = k1
        model.notes = notes
        return model

    @staticmethod
    def _release_focal(rec, width: int, cfg: CameraConfig) -> dict[str, Any]:
        """Bundle-adjust a fixed-focal model with the focal length free; keep the result only when
        the data clearly prefer it (the reprojection error drops by ``release_focal_gain``) and it
        stays plausible. A pan leaves the focal length unobservable (the error barely changes);
        a wide-angle clip with parallax pulls it to its true value."""
        import pycolmap

        before = float(rec.compute_mean_reprojection_error())
        f_before = float(next(iter(rec.cameras.values())).focal_length)
        trial = pycolmap.Reconstruction(rec)
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_extra_params = False
        ba.print_summary = False
        _bundle_adjust(trial, ba, cfg.verbose)
        after = float(trial.compute_mean_reprojection_error())
        f_after = float(next(iter(trial.cameras.values())).focal_length)
        lo, hi = cfg.f_over_w_range
        gain = 1.0 - after / before if before > 0 else 0.0
        released = gain >= cfg.release_focal_gain and lo < f_after / width < hi
        out: dict[str, Any] = {
            "focal_release": {
                "f_over_w_fixed": f_before / width,
                "f_over_w_free": f_after / width,
                "reproj_fixed_px": before,
                "reproj_free_px": after,
                "released": bool(released),
            }
        }
        if released:
            out["reconstruction"] = trial
        return out

    @staticmethod
    def _pinhole_adjust(rec, verbose: bool = False) -> None:
        """Zero the distortion of every camera and bundle-adjust with it fixed (focal length free)."""
        import pycolmap

        for cam in rec.cameras.values():
            params = np.array(cam.params, dtype=np.float64)
            params[list(cam.extra_params_idxs())] = 0.0
            cam.params = params
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_extra_params = False
        ba.print_summary = False
        _bundle_adjust(rec, ba, verbose)


def reconstruction_to_model(rec, n: int) -> Model:
    """A pycolmap Reconstruction whose images are named ``{index:05d}.png`` -> ``Model``."""
    K = np.tile(np.eye(3), (n, 1, 1))
    T = np.tile(np.eye(4), (n, 1, 1))
    registered = np.zeros(n, bool)
    frame_of: dict[int, int] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        i = int(Path(img.name).stem)
        frame_of[img.image_id] = i
        registered[i] = True
        K[i] = np.asarray(rec.cameras[img.camera_id].calibration_matrix(), dtype=np.float64)
        T[i, :3, :] = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
    pts = points_from_reconstruction(rec, frame_of)
    reproj = float(rec.compute_mean_reprojection_error()) if len(pts) else float("nan")
    return Model(K, T, registered, pts, 0.0, reproj)


register_backend("colmap", ColmapBackend)
