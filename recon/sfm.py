"""Cameras (shared intrinsics + a pose per frame) from a video in which things move.

    cameras, points = estimate_cameras(video, CameraConfig(), masks=None, workdir=None)

Default backend: COLMAP through pycolmap on the CPU. Given the dense tracks
(``estimate_cameras(..., tracks=)``, as the pipeline does), the first path is

0. ``tracks``       structure from motion on the dense tracks alone (``recon.track_sfm``: focal
   length from the fundamental matrices of frame pairs, then free in bundle adjustment;
   incremental poses; rounds that drop the tracks no static point explains). Its model must pass
   the checks below, explain the tracks nearly as well as fitted fundamental matrices
   (``track_path_max_gap``), and explain clearly more of them than the rotation-only model
   (``track_sfm.min_parallax_gain``); when it explains no more than the rotation, translation is
   not observable and the rotation-only model is taken. It runs on pans too (a rotation fitted to
   neighbouring frames can leave out the parallax the tracks show over longer gaps), not on a
   still camera.

Otherwise, SIFT features are extracted once (dynamic pixels masked out when masks are known),
matched sequentially, then mapping paths are tried in order until one passes the acceptance
checks:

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

This module chooses the path and checks its result; the COLMAP calls themselves are in
``recon.colmap_steps``, the pose utilities (candidate models, interpolation, gauge) in
``recon.poses``, the checks' measurements in ``recon.pose_checks``.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from recon.colmap_steps import (
    MAPPERS,
    SiftSettings,
    extra_params,
    extract_and_match,
    focal_guess,
    pinhole_adjust,
    quiet_colmap,
    reconstruction_to_model,
    release_focal,
    run_mapper,
    set_fixed_focal,
    write_track_database,
)
from recon.pose_checks import (
    StaticCheckConfig,
    border_band,
    camera_motion_px,
    min_scene_depth,
    static_consistency,
    track_support_of,
)
from recon.poses import Model, interpolate_poses, normalize_gauge
from recon.rotation_model import RotationModelConfig, far_shell_points, fit_rotation_model
from recon.track_ba import TrackBAConfig, refine_with_tracks
from recon.track_sfm import TrackSfMConfig, solve_on_tracks
from recon.tracks import masks_at_tracks
from recon.types import Cameras, SparsePoints, Tracks, Video

PATHS = ("tracks", "incremental", "fixed_focal", "global", "rotation_only")
COLMAP_PATHS = MAPPERS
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
    # failed only the point count, before the rotation-only fallback; () = never
    track_paths: tuple[str, ...] = ("fixed_focal",)
    track_keypoints: int = 3000  # tracks (seen in 3+ frames) drawn as keypoints for those paths
    # a track path's model must also explain the tracks nearly as well as fundamental matrices
    # fitted to them: a share of the tracks (track_support) at most this much lower (a model of a
    # moving object that covers much of the image passes the other checks; docs/cameras.md)
    track_path_max_gap: float = 0.2
    # when no path passes its checks (the poses are approximate), the pipeline estimates the
    # cameras again without the pixels that its masks stage marks as moving on those poses
    # (stillsplat.pipeline; docs/cameras.md)
    masks_pass: bool = True
    seed: int = 0
    # COLMAP threads: 1 gives the same cameras on every run (-1 = all cores, faster, not repeatable)
    num_threads: int = 1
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
    track_sfm: TrackSfMConfig = field(default_factory=TrackSfMConfig)  # the "tracks" path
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
        raise ValueError(
            f"CameraConfig.track_paths: unknown {unknown}; choose from {list(COLMAP_PATHS)}"
        )
    if cfg.backend not in _BACKENDS:
        raise ValueError(
            f"CameraConfig.backend {cfg.backend!r} is not registered; "
            f"available: {sorted(_BACKENDS)}"
        )
    backend = _BACKENDS[cfg.backend]()
    if hasattr(backend, "tracks"):
        backend.tracks = tracks
    t0 = time.process_time()
    with _workdir(workdir) as wd:
        cams, pts = backend.estimate(video, cfg, masks=masks, workdir=wd, progress=progress)
    if len(cams) != n or (cams.width, cams.height) != (video.width, video.height):
        raise RuntimeError(
            f"camera backend {cfg.backend!r} returned {len(cams)} cameras of "
            f"{cams.width}x{cams.height} for {n} frames of {video.width}x{video.height}"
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


# ----------------------------------------------------------------------------- checks and results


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
        search = _PathSearch(video, cfg, masks, workdir, progress, self.tracks)
        try:
            return search.run()
        finally:
            search.bar.close()


class _PathSearch:
    """One search for cameras: the motion tests, then the mapping paths in order, then the
    fallbacks. ``info`` collects what ends up in ``Cameras.info``."""

    def __init__(
        self,
        video: Video,
        cfg: CameraConfig,
        masks: np.ndarray | None,
        workdir: Path,
        progress: bool,
        tracks: Tracks | None,
    ) -> None:
        from tqdm import tqdm

        self.video, self.cfg, self.masks, self.wd = video, cfg, masks, workdir
        self.progress, self.tracks = progress, tracks
        self.attempts: list[dict] = []
        self.info: dict[str, Any] = {"attempts": self.attempts}
        self.bar = tqdm(total=len(cfg.paths), desc="cameras", disable=not progress, leave=False)
        # (model, path, figures) of the first model that failed only the point count
        self.near: tuple[Model, str, dict] | None = None
        # (model, info, cpu seconds) of the rotation-only model, once fitted
        self.rotation: tuple[Model, dict, float] | None = None
        self.start_focal = 0.0

    def run(self) -> tuple[Cameras, SparsePoints]:
        cfg = self.cfg
        colmap_paths = self._colmap_paths()
        if "tracks" in cfg.paths and self.tracks is not None and not self._still():
            # the tracks path first, a pan included: a rotation fitted to neighbouring frames
            # leaves out parallax that the tracks show over longer gaps, and the path's model
            # is taken only if it explains clearly more of them than the rotation does
            pan = {k: self.info.pop(k) for k in ("motion_kind", "reason") if k in self.info}
            result = self._track_path()
            if result is not None:
                return result
            self.info.update(pan)
            if self.info.get("motion_kind") == "rotation":
                colmap_paths = []
        with quiet_colmap(cfg.verbose):
            if colmap_paths:
                self._features()
            result = self._try_paths(colmap_paths, on_tracks=False) if colmap_paths else None
            # after the SIFT paths, and only when none of them left a model short only of points
            # (such a model comes first: docs/cameras.md)
            use_tracks = cfg.track_paths and self.tracks is not None
            if result is None and self.near is None and colmap_paths and use_tracks:
                self.info["track_keypoints"] = self._track_database()
                result = self._try_paths(list(cfg.track_paths), on_tracks=True)
        if result is not None:
            return result
        if self.near is not None:
            return self._near_result()
        if "rotation_only" not in cfg.paths:
            failures = "; ".join(a["path"] + ": " + ", ".join(a["reasons"]) for a in self.attempts)
            raise RuntimeError(
                f"no camera path passed its checks ({failures}); "
                "add rotation_only to CameraConfig.paths to always get cameras"
            )
        return self._rotation_only_result()

    # --- steps

    def _colmap_paths(self) -> list[str]:
        """The COLMAP paths to try: none for a still camera or a pure pan (the rotation-only
        model is exact there, and structure from motion has no baseline to work with)."""
        cfg, video, info = self.cfg, self.video, self.info
        motion = camera_motion_px(video.frames, self.masks, cfg.static.border_frac)
        info["camera_motion_px"] = motion
        paths = [p for p in cfg.paths if p in COLMAP_PATHS]
        if motion < cfg.still_camera_px and "rotation_only" in cfg.paths:
            info["reason"] = f"the camera does not move (median image motion {motion:.2f} px)"
            info["motion_kind"] = "still"
            return []
        if "rotation_only" in cfg.paths and paths and cfg.pan_min_inlier_frac <= 1:
            # A pure pan: structure from motion has no baseline (its focal length is unobservable
            # and a wrong one makes COLMAP invent parallax), the rotation-only model is exact.
            _, r_info, _ = self._rotation_fit()
            frac, res = r_info.get("inlier_frac", 0.0), r_info.get("median_residual_px", np.inf)
            info["pure_rotation_test"] = {"inlier_frac": frac, "median_residual_px": res}
            if frac >= cfg.pan_min_inlier_frac and res <= cfg.pan_max_residual_px:
                info["reason"] = (
                    f"the camera only rotates: a rotation explains {frac:.0%} of the matches "
                    f"(median residual {res:.2f} px)"
                )
                info["motion_kind"] = "rotation"
                return []
        return paths

    def _features(self) -> None:
        """SIFT features and matches, and the focal length the mappings start from."""
        cfg, video = self.cfg, self.video
        sift = SiftSettings(
            camera_model=cfg.camera_model,
            max_features=cfg.max_features,
            peak_threshold=cfg.sift_peak_threshold,
            min_features=cfg.min_features,
            low_peak_threshold=cfg.sift_low_peak_threshold,
            overlap=cfg.overlap,
            mask_dilate_px=cfg.mask_dilate_px,
            num_threads=cfg.num_threads,
        )
        self.info["features"] = extract_and_match(video.frames, self.masks, self.wd, sift)
        # start the mappings from this focal length (COLMAP's own start is the prior)
        guess = focal_guess(
            self.wd / "database.db",
            video.width,
            video.height,
            min_inliers=cfg.focal_min_inliers,
            min_pairs=cfg.focal_min_pairs,
            min_agreement=cfg.focal_min_agreement,
            focal_range=cfg.rotation.focal_range,
        )
        self.info["focal_guess"] = guess
        self.start_focal = cfg.fixed_focal or guess["focal_px"]

    def _track_database(self) -> dict[str, int]:
        cfg = self.cfg
        if len(self.tracks.xy) != len(self.video):
            raise ValueError(
                f"tracks of {len(self.tracks.xy)} frames do not match the video's {len(self.video)}"
            )
        return write_track_database(
            self.tracks,
            self.masks,
            self.wd,
            keypoints=cfg.track_keypoints,
            overlap=cfg.overlap,
            mask_dilate_px=cfg.mask_dilate_px,
            seed=cfg.seed,
        )

    def _runs(self, base: str) -> list[tuple[int, float]]:
        """(seed, focal length in the database) of each run of a path."""
        cfg, focal = self.cfg, self.start_focal
        prior = 1.2 * max(self.video.width, self.video.height)
        if base == "incremental":
            return [(cfg.seed + k, focal) for k in range(cfg.incremental_seeds)]
        if base == "fixed_focal" and not cfg.fixed_focal and abs(focal / prior - 1) > 0.1:
            return [(cfg.seed, focal), (cfg.seed, prior)]  # the estimate, then the prior
        return [(cfg.seed, focal)]

    def _try_paths(self, paths: list[str], on_tracks: bool) -> tuple[Cameras, SparsePoints] | None:
        """Map with each path (and its runs) until a model passes; its result or None.
        ``on_tracks``: on the dense tracks' database (paths named ``tracks_<path>``)."""
        for base in paths:
            path = ("tracks_" if on_tracks else "") + base
            for seed, focal in self._runs(base):
                model, figures, reasons = self._attempt(base, path, seed, focal, on_tracks)
                if model is None:
                    continue
                few_points_only = len(reasons) == 1 and len(model.points) < self.cfg.min_points
                enough = len(model.points) >= self.cfg.min_points_fallback
                if few_points_only and enough and self.near is None:
                    self.near = (model, path, figures)
                if not reasons:
                    failed = len(self.attempts) - 1
                    self.info["reason"] = "passed all checks" + (
                        f" after {failed} failed attempt(s)" if failed else ""
                    )
                    self.info["checks"] = figures
                    return finish(model, self.video, path, {**self.info, **figures})
            self.bar.update(1)
        return None

    def _attempt(
        self, base: str, path: str, seed: int, focal: float, on_tracks: bool
    ) -> tuple[Model | None, dict, list[str]]:
        """One mapping run and its checks, recorded in ``attempts``; (None, {}, reasons) when
        the mapping produced no model."""
        cfg = self.cfg
        db_name = "tracks.db" if on_tracks else "database.db"
        t0 = time.process_time()
        self.bar.set_postfix_str(path)
        set_fixed_focal(self.wd / db_name, focal)
        record: dict[str, Any] = {"path": path, "seed": seed, "start_focal_px": focal}
        try:
            model = self._map(base, seed, db_name, path)
        except RuntimeError as e:
            reasons = [str(e)]
            self.attempts.append(
                {**record, "passed": False, "reasons": reasons, "cpu_s": time.process_time() - t0}
            )
            return None, {}, reasons
        figures, reasons = check_model(model, self.video, cfg, self.masks)
        if on_tracks and model.registered.sum() >= 2:
            reasons += self._track_support_check(model, figures)
        record.update({**figures, "passed": not reasons, "reasons": reasons})
        record["cpu_s"] = time.process_time() - t0
        self.attempts.append(record)
        return model, figures, reasons

    def _map(self, base: str, seed: int, db_name: str, label: str) -> Model:
        """Map with one of COLMAP_PATHS, then make the model pinhole and, on the fixed-focal
        path, free the focal length where the data clearly prefer another value."""
        cfg = self.cfg
        rec = run_mapper(
            self.wd, base, seed, num_threads=cfg.num_threads, db_name=db_name, label=label
        )
        extra = extra_params(rec)
        k1 = extra[0] if extra else 0.0
        if (
            cfg.pinhole
            and any(abs(e) > 0 for e in extra)
            and rec.num_reg_images() >= 2
            and abs(k1) < cfg.max_abs_k1
        ):
            pinhole_adjust(rec)
        notes: dict[str, Any] = {}
        if (
            base == "fixed_focal"
            and cfg.release_focal_gain > 0
            and rec.num_reg_images() >= 2
            and rec.num_points3D() >= 50
        ):
            notes = release_focal(
                rec,
                self.video.width,
                min_gain=cfg.release_focal_gain,
                f_over_w_range=cfg.f_over_w_range,
            )
            rec = notes.pop("reconstruction", rec)
        model = reconstruction_to_model(rec, len(self.video))
        model.k1 = k1
        model.notes = notes
        return model

    def _track_support_check(self, model: Model, figures: dict) -> list[str]:
        """track_support of a model (recorded in ``figures``); the reason it fails, if it does."""
        cfg, tracks = self.cfg, self.tracks
        T = interpolate_poses(model.T, model.registered)
        support = track_support_of(tracks.xy, tracks.visible, model.K, T, model.points.xyz)
        figures["track_support"] = {k: support[k] for k in ("cameras", "fundamental")}
        cam, fund = support["cameras"], support["fundamental"]
        if cam is None or fund is None or fund - cam > cfg.track_path_max_gap:
            return [
                f"the poses explain {cam} of the tracks against {fund} for fitted fundamental "
                f"matrices (gap > {cfg.track_path_max_gap})"
            ]
        return []

    def _still(self) -> bool:
        return self.info.get("motion_kind") == "still"

    def _track_path(self) -> tuple[Cameras, SparsePoints] | None:
        """The ``tracks`` path (recon.track_sfm) and its checks; its result, or None."""
        if len(self.tracks.xy) != len(self.video):
            raise ValueError(
                f"tracks of {len(self.tracks.xy)} frames do not match the video's {len(self.video)}"
            )
        cfg, video = self.cfg, self.video
        t0 = time.process_time()
        self.bar.set_postfix_str("tracks")
        with quiet_colmap(cfg.verbose):
            res = solve_on_tracks(
                self.tracks,
                video.width,
                video.height,
                cfg.track_sfm,
                masks=self.masks,
                start_focal_px=cfg.fixed_focal,
            )
        record: dict[str, Any] = {"path": "tracks", "track_sfm": res.info}
        if res.T is None:
            record.update({"passed": False, "reasons": ["no starting pair of frames"]})
        else:
            n = len(video)
            model = Model(
                np.tile(res.K, (n, 1, 1)),
                res.T,
                res.registered,
                res.sparse_points(self.tracks, video.frames),
                0.0,
                res.reproj_px,
            )
            figures, reasons = check_model(model, video, cfg, self.masks)
            if model.registered.sum() >= 2:
                reasons += self._track_support_check(model, figures)
            # model selection: on the static part of the image (the static pixels when masks
            # are known, else the image border: a followed subject in the middle is explained
            # by a camera orbiting it as well as by a pan), the poses must explain clearly more
            # of the tracks than a rotation
            region = self._region_tracks()
            rotation = self._rotation_support(region)
            T = interpolate_poses(model.T, model.registered)
            general = track_support_of(region.xy, region.visible, model.K, T, model.points.xyz)[
                "cameras"
            ]
            figures["selection"] = {
                "region": "static" if self.masks is not None else "border",
                "poses_track_support": general,
                "rotation_track_support": rotation,
            }
            gain = cfg.track_sfm.min_parallax_gain
            if rotation is not None and general is not None and general < rotation + gain:
                reasons.append(
                    f"on the {figures['selection']['region']} tracks the poses explain {general}, "
                    f"a rotation {rotation}: no parallax to observe translation "
                    f"(a gain of {gain} is needed)"
                )
                self.info["reason"] = reasons[-1]
                self.info["motion_kind"] = "rotation"
            record.update({**figures, "passed": not reasons, "reasons": reasons})
            if not reasons:
                record["cpu_s"] = time.process_time() - t0
                self.attempts.append(record)
                self.info["reason"] = "passed all checks"
                self.info["checks"] = figures
                self.info["focal"] = {
                    "px": res.info["focal_px"],
                    "std_px": res.info["focal_std_px"],
                    "start_px": res.info["start_focal_px"],
                    "source": res.info["focal_source"] + ", then bundle adjustment",
                }
                return finish(model, video, "tracks", {**self.info, **figures})
        record["cpu_s"] = time.process_time() - t0
        self.attempts.append(record)
        return None

    def _region_tracks(self) -> Tracks:
        """The tracks, visible only where they are on static pixels (masks known) or in the
        image border band (``cfg.static.border_frac``)."""
        tracks, (n, h, w) = self.tracks, self.video.frames.shape[:3]
        if self.masks is not None:
            region = ~self.masks
        else:
            region = np.broadcast_to(border_band(h, w, self.cfg.static.border_frac), (n, h, w))
        return Tracks(tracks.xy, masks_at_tracks(region, tracks.xy, tracks.visible))

    def _rotation_fit(self) -> tuple[Model, dict, float]:
        """The rotation-only model, its info and the CPU seconds of its fit (fitted once)."""
        if self.rotation is None:
            t0 = time.process_time()
            model, info = rotation_only_model(self.video, self.cfg, self.masks, self.progress)
            self.rotation = (model, info, time.process_time() - t0)
        return self.rotation

    def _rotation_support(self, tracks: Tracks) -> float | None:
        """Share of ``tracks`` that the rotation-only model explains (``track_support``)."""
        if "rotation_only" not in self.cfg.paths:
            return None
        model = self._rotation_fit()[0]
        support = track_support_of(tracks.xy, tracks.visible, model.K, model.T, model.points.xyz)
        return support["cameras"]

    # --- fallbacks

    def _near_result(self) -> tuple[Cameras, SparsePoints]:
        model, path, figures = self.near
        min_points = self.cfg.min_points
        self.info["reason"] = (
            f"no path passed every check; {path} failed only the point count "
            f"({figures['points']} < {min_points}) and is used"
        )
        self.info["warnings"] = [f"few sparse points: {figures['points']} < {min_points}"]
        self.info["checks"] = figures
        return finish(model, self.video, path, {**self.info, **figures})

    def _rotation_only_result(self) -> tuple[Cameras, SparsePoints]:
        cfg, video, info = self.cfg, self.video, self.info
        model, rinfo, dt = self._rotation_fit()
        t0 = time.process_time() - dt  # the attempt's time includes the fit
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
                f"the rotation-only model explains only {frac:.0%} of the matches: the camera "
                "also translates and no reconstruction passed its checks; poses are approximate"
            )
        self.attempts.append(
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
        info["far_depth"] = cfg.rotation.shell_radius  # recon.depth uses it: depth is unobservable
        return finish(model, video, "rotation_only", {**info, **figures})


register_backend("colmap", ColmapBackend)
