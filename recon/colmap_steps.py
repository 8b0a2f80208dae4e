"""The pycolmap steps of the structure-from-motion paths, each a plain function on a work folder.

    stats = extract_and_match(frames, masks, wd, SiftSettings(...))  # wd/images, wd/database.db
    write_track_database(tracks, masks, wd, keypoints=3000, ...)     # wd/tracks.db
    guess = focal_guess(wd / "database.db", width, height, ...)
    set_fixed_focal(wd / "database.db", guess["focal_px"])
    rec = run_mapper(wd, "incremental", seed=0, num_threads=1)
    model = reconstruction_to_model(rec, len(frames))

Images in the work folder are named ``{index:05d}.png``. Which step runs when, and what a result
must pass, is decided in ``recon.sfm``; this module only drives COLMAP.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2  # load OpenCV before pycolmap: the other order breaks cv2's PNG writer (zlib clash)
import numpy as np

from recon.colmap_io import load_pycolmap, points_from_reconstruction
from recon.morphology import dilate_masks
from recon.poses import Model
from recon.tracks import masks_at_tracks
from recon.types import Tracks

MAPPERS = ("incremental", "fixed_focal", "global")


@contextlib.contextmanager
def quiet_colmap(verbose: bool) -> Iterator[None]:
    """COLMAP's log at fatal level only inside the block (failures are recorded in
    ``Cameras.info`` instead), or all of it when ``verbose``."""
    pycolmap = load_pycolmap()

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 3
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def bundle_adjust(rec, options, *, ceres: bool = False):
    """Bundle-adjust ``rec`` in place as ``pycolmap.bundle_adjustment`` does (every registered
    image, the gauge fixed by two cameras, observations behind a camera dropped first), without
    calling it: it resets glog's flags, after which glog writes log files into the system temp
    folder. On one thread the two give the same result bit for bit. Returns the solved adjuster
    (``ceres``: a Ceres one, for ``pycolmap.estimate_ba_covariance``), or None when nothing is
    registered."""
    pycolmap = load_pycolmap()
    if rec.num_reg_frames() == 0:
        return None
    pycolmap.ObservationManager(rec).filter_observations_with_negative_depth()
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    create = (
        pycolmap.create_default_ceres_bundle_adjuster
        if ceres
        else pycolmap.create_default_bundle_adjuster
    )
    adjuster = create(options, config, rec)
    adjuster.solve()
    rec.update_point_3d_errors()
    return adjuster


@dataclass(frozen=True)
class SiftSettings:
    """Feature extraction and sequential matching (the ``CameraConfig`` fields of the same
    names)."""

    camera_model: str
    max_features: int
    peak_threshold: float
    min_features: int  # median features per image below which ...
    low_peak_threshold: float  # ... features are extracted again with this threshold
    overlap: int
    mask_dilate_px: int
    num_threads: int


def extract_and_match(
    frames: np.ndarray,  # [N, H, W, 3] uint8
    masks: np.ndarray | None,  # [N, H, W] bool, True = dynamic: no features there
    wd: Path,
    sift: SiftSettings,
) -> dict[str, float]:
    """SIFT features of every frame into ``wd/database.db`` (one shared camera), matched
    sequentially; returns the threshold used and the median feature count per image."""
    pycolmap = load_pycolmap()

    img_dir, mask_dir, db = wd / "images", wd / "masks", wd / "database.db"
    for p in (img_dir, mask_dir):
        p.mkdir(parents=True, exist_ok=True)
    if db.exists():
        db.unlink()
    grown = None if masks is None else dilate_masks(masks, sift.mask_dilate_px, "square")
    for i, frame in enumerate(frames):
        name = f"{i:05d}.png"
        cv2.imwrite(str(img_dir / name), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if grown is not None:
            mask = np.where(grown[i], 0, 255).astype(np.uint8)
            cv2.imwrite(str(mask_dir / f"{name}.png"), mask)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = sift.camera_model
    if masks is not None:
        reader.mask_path = str(mask_dir)
    # Low-contrast footage gives few SIFT features at the default threshold: extract again
    # with a lower one when the median image has fewer than min_features.
    for threshold in (sift.peak_threshold, sift.low_peak_threshold):
        if db.exists():
            db.unlink()
        ext = pycolmap.FeatureExtractionOptions()
        ext.use_gpu = False
        ext.num_threads = sift.num_threads
        ext.sift.max_num_features = sift.max_features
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
                database.num_keypoints_for_image(im.image_id) for im in database.read_all_images()
            ]
        finally:
            database.close()
        stats = {
            "peak_threshold": threshold,
            "median_features": float(np.median(counts)) if counts else 0.0,
        }
        if stats["median_features"] >= sift.min_features or threshold <= sift.low_peak_threshold:
            break
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = sift.overlap
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = sift.num_threads
    pycolmap.match_sequential(
        str(db), matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
    )
    return stats


def write_track_database(
    tracks: Tracks,
    masks: np.ndarray | None,  # [N, H, W] bool, True = dynamic
    wd: Path,
    *,
    keypoints: int,
    overlap: int,
    mask_dilate_px: int,
    seed: int,
) -> dict[str, int]:
    """``wd/tracks.db``: the SIFT database's camera and images, with a random subsample of the
    dense tracks (seen in 3+ frames, outside the grown masks when known) as the keypoints and
    the tracks seen in both frames of each sequential pair as its matches, verified by COLMAP
    as the SIFT matches are."""
    pycolmap = load_pycolmap()

    xy, vis = tracks.xy, tracks.visible.copy()
    n = len(xy)
    if xy.shape[:2] != vis.shape:
        raise ValueError(f"tracks: xy {xy.shape[:2]} and visible {vis.shape} disagree")
    if masks is not None:
        if len(masks) != n:
            raise ValueError(f"tracks of {n} frames do not match the {len(masks)} masks")
        vis &= ~masks_at_tracks(dilate_masks(masks, mask_dilate_px, "square"), xy, vis)
    candidates = np.flatnonzero(vis.sum(0) >= 3)
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(candidates, min(keypoints, len(candidates)), replace=False))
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
            for j in range(i + 1, min(n, i + 1 + overlap)):
                both = (index[i] >= 0) & (index[j] >= 0)
                if both.sum() >= 15:
                    m = np.stack([index[i, both], index[j, both]], 1).astype(np.uint32)
                    db.write_matches(ids[i], ids[j], m)
                    pairs.append(f"{i:05d}.png {j:05d}.png\n")
    finally:
        db.close()
    (wd / "track_pairs.txt").write_text("".join(pairs))
    pycolmap.verify_matches(
        str(db_path), str(wd / "track_pairs.txt"), pycolmap.TwoViewGeometryOptions()
    )
    return {"tracks": len(keep), "pairs": len(pairs)}


def focal_guess(
    db_path: Path,
    width: int,
    height: int,
    *,
    min_inliers: int,
    min_pairs: int,
    min_agreement: float,
    focal_range: tuple[float, float],
) -> dict[str, Any]:
    """Focal length from COLMAP's verified two-view geometries: the fundamental matrices of
    the general pairs when they dominate (a translating camera), else the homographies of
    the panoramic pairs (a rotating camera), else the prior 1.2 max(W, H)."""
    pycolmap = load_pycolmap()

    from recon.focal import focal_from_fundamentals, focal_from_homographies

    db = pycolmap.Database.open(str(db_path))
    try:
        _, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    C = pycolmap.TwoViewGeometryConfiguration
    general = {int(C.CALIBRATED), int(C.UNCALIBRATED)}
    panoramic = {int(C.PANORAMIC), int(C.PLANAR_OR_PANORAMIC)}
    strong = [g for g in geometries if len(g.inlier_matches) >= min_inliers]
    Fs = [g.F for g in strong if g.F is not None and int(g.config) in general]
    Hs = [g.H for g in strong if g.H is not None and int(g.config) in panoramic]
    w, h = width, height
    out: dict[str, Any] = {
        "general_pairs": len(Fs),
        "panoramic_pairs": len(Hs),
        "pairs": len(geometries),
    }
    f_F, agreement = (
        focal_from_fundamentals(Fs, w, h, focal_range)
        if len(Fs) >= min_pairs
        else (float("nan"), 0.0)
    )
    out["fundamental_agreement"] = agreement
    if len(Fs) >= len(Hs) and agreement >= min_agreement:
        out.update({"focal_px": f_F, "source": "fundamental matrices"})
    elif len(Hs) >= min_pairs and len(Hs) > len(Fs):
        out.update(
            {
                "focal_px": focal_from_homographies(Hs, w, h, focal_range),
                "source": "homographies",
            }
        )
    else:
        out.update({"focal_px": 1.2 * max(w, h), "source": "prior 1.2 max(W, H) (too few pairs)"})
    out["f_over_w"] = out["focal_px"] / w
    return out


def set_fixed_focal(db_path: Path, focal: float) -> None:
    """Set the database cameras' focal length (and zero distortion) as a prior the mapping
    starts from (and keeps, on the fixed-focal path)."""
    pycolmap = load_pycolmap()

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


def run_mapper(
    wd: Path,
    mapper: str,
    seed: int,
    *,
    num_threads: int,
    db_name: str = "database.db",
    label: str | None = None,
):
    """Map ``wd/db_name`` with one of ``MAPPERS`` (``fixed_focal``: incremental with the focal
    length and distortion fixed); the model is written to ``wd/sparse_<label>_<seed>[_k]``.
    Returns the reconstruction with the most registered images, then points."""
    pycolmap = load_pycolmap()

    if mapper not in MAPPERS:
        raise ValueError(f"run_mapper: unknown mapper {mapper!r}; choose from {list(MAPPERS)}")
    db, img_dir = wd / db_name, wd / "images"
    label = label or mapper
    out = wd / f"sparse_{label}_{seed}"
    k = 1
    while out.exists():  # a path run again (another start focal length) keeps its own model
        out, k = wd / f"sparse_{label}_{seed}_{k}", k + 1
    out.mkdir(parents=True, exist_ok=True)
    if mapper in ("incremental", "fixed_focal"):
        opts = pycolmap.IncrementalPipelineOptions()
        opts.multiple_models = False
        opts.num_threads = num_threads
        opts.random_seed = seed
        if mapper == "fixed_focal":
            opts.ba_refine_focal_length = False
            opts.ba_refine_extra_params = False
            opts.mapper.abs_pose_refine_focal_length = False
            opts.mapper.abs_pose_refine_extra_params = False
        recs = pycolmap.incremental_mapping(str(db), str(img_dir), str(out), options=opts)
    else:
        opts = pycolmap.GlobalPipelineOptions()
        opts.multiple_models = False
        opts.num_threads = num_threads
        opts.random_seed = seed
        recs = pycolmap.global_mapping(str(db), str(img_dir), str(out), options=opts)
    if not recs:
        raise RuntimeError(f"{mapper} mapping produced no model")
    return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def extra_params(rec) -> list[float]:
    """The distortion parameters of the reconstruction's (shared) camera."""
    cam = next(iter(rec.cameras.values()))
    return [float(cam.params[i]) for i in cam.extra_params_idxs()]


def pinhole_adjust(rec) -> None:
    """Zero the distortion of every camera and bundle-adjust with it fixed (focal length free)."""
    pycolmap = load_pycolmap()

    for cam in rec.cameras.values():
        params = np.array(cam.params, dtype=np.float64)
        params[list(cam.extra_params_idxs())] = 0.0
        cam.params = params
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_extra_params = False
    ba.print_summary = False
    bundle_adjust(rec, ba)


def release_focal(
    rec,
    width: int,
    *,
    min_gain: float,
    f_over_w_range: tuple[float, float],
) -> dict[str, Any]:
    """Bundle-adjust a fixed-focal model with the focal length free; keep the result only when
    the data clearly prefer it (the reprojection error drops by ``min_gain``) and it stays
    plausible. A pan leaves the focal length unobservable (the error barely changes); a
    wide-angle clip with parallax pulls it to its true value. Returns ``{"focal_release":
    figures}``, plus ``"reconstruction"`` (the adjusted copy) when it is kept."""
    pycolmap = load_pycolmap()

    before = float(rec.compute_mean_reprojection_error())
    f_before = float(next(iter(rec.cameras.values())).focal_length)
    trial = pycolmap.Reconstruction(rec)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_extra_params = False
    ba.print_summary = False
    bundle_adjust(trial, ba)
    after = float(trial.compute_mean_reprojection_error())
    f_after = float(next(iter(trial.cameras.values())).focal_length)
    lo, hi = f_over_w_range
    gain = 1.0 - after / before if before > 0 else 0.0
    released = gain >= min_gain and lo < f_after / width < hi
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
