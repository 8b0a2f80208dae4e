"""Training windows for the trajectory classifier from synthetic clips (``recon.synthetic``).

Each clip (deterministic in its seed) gives one window of feature trajectories with labels. The
geometry the features are computed from is drawn per clip so that the classifier sees what the
real pipeline produces, not only the exact ground truth:

- tracks: ground-truth tracks of a query grid in the reference frame, with jitter, drift,
  dropouts, flow "bleeding" (background tracks next to a moving object partly dragged along, still
  labelled static) and stochastic background motion (water-like texture, labelled static); or the
  tracks computed by ``recon.tracks.compute_tracks`` (labels from the ground-truth masks);
- cameras: ground truth, perturbed (rotation, translation direction, focal), or rotation-only
  (translations dropped, as the pan fallback of the camera stage produces);
- depth: ground truth, degraded like multi-view depth (smooth log-depth error, holes, wrong and
  low-confidence depth on moving objects), ``recon.depth.estimate_depth``, or none.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch

from recon.tracks import masks_at_tracks
from recon.types import Cameras, Depth, Tracks
from segmentation.features import FeatureConfig, WindowFeatures, window_features


@dataclass
class SynthDataConfig:
    num_frames: int = 10  # frames of the window taken from each clip
    computed_lead_frames: int = (
        5  # clips with computed tracks start this many frames before the window
    )
    grid: tuple[int, int] = (72, 40)  # ground-truth track queries in the reference frame (nx, ny)
    computed_tracks_share: float = 0.5  # clips whose tracks come from recon.tracks.compute_tracks
    estimated_depth_share: float = 0.3  # clips whose depth comes from recon.depth.estimate_depth
    degraded_depth_share: float = 0.4  # clips with degraded ground-truth depth
    no_depth_share: float = 0.15  # clips without depth
    perturbed_camera_share: float = 0.5
    rotation_only_share: float = 0.15
    rot_noise_deg: float = 0.3  # per-frame rotation noise of perturbed cameras
    focal_noise: float = 0.1  # relative focal error of perturbed cameras
    jitter_px: tuple[float, float] = (0.0, 0.5)  # per-frame track noise (pixels at 427 px width)
    drift_px: tuple[float, float] = (0.0, 0.3)  # random-walk drift per frame
    dropout: tuple[float, float] = (0.0, 0.1)  # share of (track, frame) observations dropped
    bleed_share: float = 0.5  # clips with flow bleeding around moving objects
    texture_motion_share: float = 0.2  # clips with a stochastically moving background patch
    synthetic: dict[str, Any] = field(
        default_factory=dict
    )  # overrides for recon.synthetic.SyntheticConfig


@dataclass
class TrainingWindow:
    traj: np.ndarray  # [K, T, C] float32
    visible: np.ndarray  # [K, T] bool
    sem: np.ndarray  # [K, S] float32
    label: np.ndarray  # [K] bool, True = dynamic
    xy: np.ndarray  # [K, T, 2] float32
    frames: np.ndarray  # [T] frame indices
    ref: int
    info: dict[str, Any]


def _optional(module: str, name: str):
    try:
        mod = __import__(module, fromlist=[name])
        return getattr(mod, name)
    except (ImportError, AttributeError):
        return None


def available_sources() -> dict[str, bool]:
    """Which real-pipeline stages can be used for training geometry."""
    return {
        "compute_tracks": _optional("recon.tracks", "compute_tracks") is not None,
        "estimate_depth": _optional("recon.depth", "estimate_depth") is not None,
    }


# ----------------------------------------------------------------------------- noise models


def _random_rotation(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    return cv2.Rodrigues(rng.normal(0, sigma_rad, 3))[0]


def perturb_cameras(
    cams: Cameras, rng: np.random.Generator, rot_deg: float, focal_rel: float
) -> Cameras:
    """Rotation noise per frame, translation-direction noise, one focal error for the clip."""
    T = cams.T_cam_world.copy()
    K = cams.K.copy()
    f = float(np.exp(rng.normal(0, focal_rel)))
    K[:, 0, 0] *= f
    K[:, 1, 1] *= f
    base = np.linalg.norm(T[:, :3, 3] - T[:1, :3, 3], axis=-1).max()
    for i in range(len(T)):
        dR = _random_rotation(rng, np.deg2rad(rot_deg))
        T[i, :3, :3] = dR @ T[i, :3, :3]
        T[i, :3, 3] = dR @ T[i, :3, 3] + rng.normal(0, 0.05 * base + 1e-9, 3)
    return Cameras(
        K, T, cams.width, cams.height, list(cams.names), {**cams.info, "perturbed": True}
    )


def rotation_only(cams: Cameras) -> Cameras:
    """The same rotations with every camera centre at the origin."""
    T = cams.T_cam_world.copy()
    T[:, :3, 3] = 0.0
    return Cameras(
        cams.K.copy(),
        T,
        cams.width,
        cams.height,
        list(cams.names),
        {**cams.info, "rotation_only": True},
    )


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    h, w = shape
    small = rng.normal(
        0, 1, (max(2, cells * h // max(h, w)), max(2, cells * w // max(h, w)))
    ).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def degrade_depth(depth: np.ndarray, dynamic: np.ndarray, rng: np.random.Generator) -> Depth:
    """Ground-truth depth [N, H, W] -> what multi-view depth looks like: errors, holes, bad moving
    parts."""
    n, h, w = depth.shape
    out = depth.astype(np.float32).copy()
    conf = np.zeros_like(out)
    sigma = rng.uniform(0.02, 0.15)
    for t in range(n):
        err = sigma * _smooth_field(
            rng, (h, w), int(rng.integers(3, 12))
        ) + 0.3 * sigma * rng.normal(0, 1, (h, w))
        out[t] *= np.exp(err).astype(np.float32)
        c = np.clip(rng.uniform(0.5, 1.0) - np.abs(err) * 2, 0, 1)
        # moving objects: triangulation of a moving point gives a wrong depth
        bad = np.exp(rng.normal(0, 0.6) + 0.3 * _smooth_field(rng, (h, w), 6))
        out[t][dynamic[t]] *= bad[dynamic[t]]
        c[dynamic[t]] = rng.uniform(0.0, 0.4)
        holes = _smooth_field(rng, (h, w), 8) > rng.uniform(0.8, 2.0)
        out[t][holes] = 0.0
        c[holes] = 0.0
        conf[t] = c
    return Depth(out, conf.astype(np.float32))


def noisy_tracks(
    tracks: Tracks,
    dynamic: np.ndarray,  # [K] bool
    ref: int,
    rng: np.random.Generator,
    cfg: SynthDataConfig,
    scale: float,  # pixels per 427-px-width pixel
) -> Tracks:
    """Jitter, drift away from the reference frame, dropouts, flow bleeding, stochastic background
    motion."""
    xy = tracks.xy.astype(np.float64).copy()
    vis = tracks.visible.copy()
    n, k = vis.shape
    jit = rng.uniform(*cfg.jitter_px) * scale
    drift = rng.uniform(*cfg.drift_px) * scale
    steps = rng.normal(0, drift, (n, k, 2))
    steps[ref] = 0
    walk = np.zeros_like(xy)
    for t in range(ref + 1, n):
        walk[t] = walk[t - 1] + steps[t]
    for t in range(ref - 1, -1, -1):
        walk[t] = walk[t + 1] + steps[t]
    xy += walk + rng.normal(0, jit, xy.shape) * (np.arange(n) != ref)[:, None, None]
    if rng.random() < cfg.bleed_share and dynamic.any() and (~dynamic).any():
        from scipy.spatial import cKDTree

        radius = rng.uniform(3, 15) * scale
        strength = rng.uniform(0.3, 1.0)
        p = tracks.xy[ref].astype(np.float64)
        tree = cKDTree(p[dynamic])
        d, j = tree.query(p[~dynamic])
        near = d < radius
        idx_static = np.flatnonzero(~dynamic)[near]
        idx_dyn = np.flatnonzero(dynamic)[j[near]]
        w = (strength * (1 - d[near] / radius))[None, :, None]
        motion = tracks.xy[:, idx_dyn] - tracks.xy[ref, idx_dyn][None]
        own = tracks.xy[:, idx_static] - tracks.xy[ref, idx_static][None]
        xy[:, idx_static] += w * (motion - own)
    if rng.random() < cfg.texture_motion_share and (~dynamic).any():
        p = tracks.xy[ref]
        c = p[rng.choice(np.flatnonzero(~dynamic))]
        r = rng.uniform(0.1, 0.35) * scale * 427
        inside = (~dynamic) & (np.linalg.norm(p - c, axis=-1) < r)
        amp = rng.uniform(0.3, 2.0) * scale
        steps = rng.normal(0, amp, (n, int(inside.sum()), 2))
        steps[ref] = 0
        wob = np.zeros_like(steps)
        for t in range(ref + 1, n):
            wob[t] = 0.7 * wob[t - 1] + steps[t]
        for t in range(ref - 1, -1, -1):
            wob[t] = 0.7 * wob[t + 1] + steps[t]
        xy[:, inside] += wob
    drop = rng.random(vis.shape) < rng.uniform(*cfg.dropout)
    drop[ref] = False
    vis &= ~drop
    return Tracks(xy.astype(np.float32), vis)


def _mask_labels(tracks: Tracks, masks: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Majority of the GT mask at a track's visible positions in ``frames`` -> [K] bool."""
    vis = tracks.visible[frames]
    lab = masks_at_tracks(masks[frames], tracks.xy[frames], vis)
    return lab.sum(0) * 2 > np.maximum(vis.sum(0), 1)


# ----------------------------------------------------------------------------- one clip


def _choose(rng: np.random.Generator, shares: dict[str, float]) -> str:
    names = list(shares)
    p = np.array([max(0.0, shares[k]) for k in names], np.float64)
    if p.sum() <= 0:
        return names[-1]
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def make_training_window(
    seed: int,
    cfg: SynthDataConfig,
    feat_cfg: FeatureConfig,
    backbone: torch.nn.Module | None,
) -> TrainingWindow:
    """One labelled window of feature trajectories from the synthetic clip of ``seed``."""
    from recon.synthetic import make_clip
    from segmentation.backbone import semantic_maps

    rng = np.random.default_rng([seed, 7])
    sources = available_sources()
    computed = sources["compute_tracks"] and rng.random() < cfg.computed_tracks_share
    # with computed tracks the window starts after the tracker's first re-seeding window, so its
    # tracks mix long-lived ones and ones born at the window's reference frame, as in a long video
    start = cfg.computed_lead_frames if computed else 0
    synth = dict(cfg.synthetic)
    synth["num_frames"] = cfg.num_frames + start
    clip = make_clip(seed, **synth)
    n = len(clip.video)
    W, H = clip.cameras.width, clip.cameras.height
    scale = W / 427.0
    ref = start + min(n - start, feat_cfg.window) // 2
    masks = clip.video.gt_masks

    # tracks
    track_src = "gt"
    flows: dict = {}  # flows shared by the track and depth stages, as in the pipeline
    if computed:
        track_src = "computed"
        compute_tracks = _optional("recon.tracks", "compute_tracks")
        tracks = compute_tracks(clip.video.frames, flows=flows)
        label_all = _mask_labels(tracks, masks, np.arange(start, min(n, start + feat_cfg.window)))
    else:
        from recon.tracks import grid_points

        grid = grid_points(W, H, *cfg.grid)
        queries = np.concatenate([np.full((len(grid), 1), float(ref)), grid], 1)
        gt, label_all = clip.gt_tracks(queries)
        tracks = noisy_tracks(gt, label_all, ref, rng, cfg, scale)

    # cameras
    cam_src = _choose(
        rng,
        {
            "perturbed": cfg.perturbed_camera_share,
            "rotation_only": cfg.rotation_only_share,
            "gt": 1 - cfg.perturbed_camera_share - cfg.rotation_only_share,
        },
    )
    cams = clip.cameras
    if cam_src == "perturbed":
        cams = perturb_cameras(cams, rng, cfg.rot_noise_deg, cfg.focal_noise)
    elif cam_src == "rotation_only":
        cams = rotation_only(cams)
        if rng.random() < 0.5:  # the rotation-only fit also estimates the focal length
            cams = perturb_cameras(cams, rng, 0.5 * cfg.rot_noise_deg, cfg.focal_noise)
            cams.T_cam_world[:, :3, 3] = 0.0

    # depth
    shares = {
        "estimated": cfg.estimated_depth_share if sources["estimate_depth"] else 0.0,
        "degraded": cfg.degraded_depth_share,
        "none": cfg.no_depth_share,
    }
    shares["gt"] = max(0.0, 1.0 - sum(shares.values()))
    depth_src = _choose(rng, shares)
    if cam_src == "rotation_only":
        # the pan fallback has no usable depth: a far shell of constant depth and low confidence
        depth_src = "shell"
        depth = Depth(
            np.full(clip.depth.shape, 100.0, np.float32), np.zeros(clip.depth.shape, np.float32)
        )
    elif depth_src == "estimated":
        estimate_depth = _optional("recon.depth", "estimate_depth")
        depth = estimate_depth(clip.video.frames, cams, None, flows=flows)
    elif depth_src == "degraded":
        depth = degrade_depth(clip.depth, masks, rng)
    elif depth_src == "gt":
        depth = Depth(clip.depth.astype(np.float32), np.ones_like(clip.depth, np.float32))
    else:
        depth = None

    sem = None
    if backbone is not None:
        sem = semantic_maps(
            backbone, torch.from_numpy(clip.video.frames), stride=feat_cfg.sem_stride
        ).numpy()
    wf: WindowFeatures = window_features(tracks, cams, depth, sem, start, feat_cfg)
    info = {
        "seed": seed,
        "tracks": track_src,
        "cameras": cam_src,
        "depth": depth_src,
        "motion": clip.cameras.info.get("motion"),
        "num_frames": n,
        "dynamic_share": float(label_all[wf.track_ids].mean()) if len(wf) else 0.0,
    }
    return TrainingWindow(
        wf.traj, wf.visible, wf.sem, label_all[wf.track_ids], wf.xy, wf.frames, wf.ref, info
    )
