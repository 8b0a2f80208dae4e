"""Dynamic masks of a video: track probabilities -> coarse masks -> point-query refinement.

    masks = segment_video(video, tracks, cameras, depth, SegmentationConfig())
    masks.coarse  # [N, H, W] float32 probability that a pixel is dynamic
    masks.final   # [N, H, W] bool after refinement

Coarse masks: every track of every window is classified by the trajectory classifier; its
probability is splatted at its positions in the window's frames with a Gaussian whose width
follows the track spacing, and normalised by the splatted weights (normalised convolution), so
that the map interpolates between tracks. The splat is edge-aware (a joint bilateral filter
guided by the frame): a track's weight also falls off with the colour difference between the
pixel and the track's own pixel, so that an object's probability stops at its outline instead of
spreading into the background beside it. Far from any track the probability is 0. Pixels above
the classification threshold α (the paper's 0.7) form the coarse mask, which the refinement
(Algorithm 1) grows to the segments it overlaps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from recon.tracks import masks_at_tracks, pixels_at_tracks
from recon.types import Cameras, Depth, Masks, Tracks, Video
from segmentation.backbone import BackboneConfig, build_backbone, semantic_maps
from segmentation.features import FeatureConfig, WindowFeatures, video_features
from segmentation.network import NetworkConfig, TrajectoryClassifier
from segmentation.refine import RefineConfig, build_segmenter, lab_image, refine_masks

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "segmenter.pt"


@dataclass
class SegmentationConfig:
    weights: str | None = None  # classifier weights; None = the ones shipped in segmentation/weights/
    threshold: float = 0.7  # α: tracks / pixels above this probability are dynamic
    splat_sigma: float = 0.7  # Gaussian splat width, as a share of the track spacing
    min_weight: float = 0.05  # pixels with less splatted weight than this have no evidence (p = 0)
    # edge-aware splat: a track's weight also falls off with the Lab colour difference between it
    # and the pixel, with this width (chosen on synthetic validation clips); None = plain Gaussian
    splat_colour_sigma: float | None = 8.0
    max_tracks: int = 4096  # tracks per classifier call (larger windows are split)
    tracks_per_window: int | None = None  # tracks classified per window; None = the weights' feature setting
    device: str | None = None  # torch device for the classifier and backbone; None = cpu
    progress: bool = True
    features: FeatureConfig = field(default_factory=FeatureConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    # temporal vote on the refined masks (temporal_vote): better masks on DAVIS, but it masks some
    # static pixels in every frame that were trained now and then, and blackswan's reconstruction
    # suffers (README, Temporal vote); off by default
    temporal_vote: bool = False
    vote_radius: int = 4  # frames on each side
    vote_share: float = 0.5  # share of the frames reached along the flow that must be dynamic
    # propagation along the tracks (propagate_along_tracks): a point of the scene is static or
    # dynamic for the whole clip, so a track that lies in the coarse mask in at least
    # propagate_share of its visible frames is dynamic in all of them; its positions join the
    # seeds of the refinement. Catches an object that the classifier sees moving in some windows
    # only (the demo's ellipsoid), but spreads false positives just as well: worse masks and
    # reconstructions on DAVIS (README, Propagation along the tracks); off by default
    propagate: bool = False
    propagate_share: float = 0.4
    propagate_min_frames: int = 6  # tracks visible in fewer frames are not propagated
    # a flagged track is dynamic only in the frames where its pixel's Lab colour lies within this
    # distance of its median colour inside the mask (a track that drifts off the object, or a
    # background track under a loose mask, keeps its other frames static); None = all its frames
    propagate_colour_tol: float | None = 15.0
    # co-moving neighbours: a track that is not flagged but keeps its offset to a dynamic track
    # within this share of max(W, H) over their common frames (at least propagate_min_frames,
    # the two within twice the track spacing) moves with it and joins the propagated tracks, with
    # its common frames as the ones inside the mask: new tracks seeded on an object in frames
    # where the classifier takes it for static reach the frames that only they see; None = off
    propagate_comotion: float | None = None


def save_classifier(path: str | Path, model: TrajectoryClassifier, features: FeatureConfig, info: dict[str, Any]) -> None:
    """Write weights + the configs they were trained with (atomic)."""
    from common.config import to_dict
    from common.atomic import atomic_path

    state = {k: v.detach().cpu().half() if v.is_floating_point() else v for k, v in model.state_dict().items()}
    payload = {"state_dict": state, "network": to_dict(model.cfg), "features": to_dict(features), "info": info}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def weights_digest(path: str | Path | None = None) -> str | None:
    """SHA-1 of a classifier weights file (``None``: the shipped one), None when it does not
    exist: retrained weights written over the same path change it."""
    import hashlib

    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        return None
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_classifier(path: str | Path | None = None, device: str | torch.device | None = None) -> tuple[TrajectoryClassifier, FeatureConfig, dict]:
    """Load weights written by :func:`save_classifier`; returns (model in eval mode, feature config, info)."""
    from common.config import build_config

    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"classifier weights {path} do not exist; train them with `python apps/train_segmenter.py` "
            "or set segmentation.weights to a trained file"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors come in many types
        raise ValueError(f"{path} is not a trajectory-classifier file ({e}); retrain or point segmentation.weights elsewhere") from e
    try:
        net_cfg = build_config(NetworkConfig, payload["network"])
        feat_cfg = build_config(FeatureConfig, payload["features"])
        model = TrajectoryClassifier(net_cfg)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()})
    except (KeyError, RuntimeError, ValueError) as e:
        raise ValueError(f"{path} is not a trajectory-classifier file ({e}); retrain or point segmentation.weights elsewhere") from e
    model.eval()
    if device is not None:
        model.to(device)
    return model, feat_cfg, dict(payload.get("info", {}))


@torch.no_grad()
def classify_windows(
    model: TrajectoryClassifier, windows: list[WindowFeatures], *, max_tracks: int = 4096, progress: bool = False
) -> list[np.ndarray]:
    """Probability [K] that each track of each window is dynamic."""
    device = next(model.parameters()).device
    out = []
    for wf in tqdm(windows, desc="classify", disable=not progress, leave=False):
        k = len(wf)
        probs = np.zeros(k, np.float32)
        for s in range(0, k, max_tracks):
            sl = slice(s, s + max_tracks)
            logits = model(
                torch.from_numpy(wf.traj[sl])[None].to(device),
                torch.from_numpy(wf.visible[sl])[None].to(device),
                torch.from_numpy(wf.sem[sl])[None].to(device),
            )
            probs[sl] = torch.sigmoid(logits[0]).cpu().numpy()
        out.append(probs)
    return out


def track_spacing(tracks: Tracks) -> float:
    """Median distance from a visible track to its nearest visible neighbour (pixels)."""
    from scipy.spatial import cKDTree

    dists = []
    n = len(tracks.xy)
    for t in np.linspace(0, n - 1, min(n, 5)).astype(int):
        p = tracks.xy[t][tracks.visible[t]]
        if len(p) >= 2:
            d, _ = cKDTree(p).query(p, k=2)
            dists.append(d[:, 1])
    return float(np.median(np.concatenate(dists))) if dists else 8.0


def window_spacing(windows: list[WindowFeatures]) -> float:
    """Median nearest-neighbour distance of the classified tracks in their reference frames (pixels)."""
    from scipy.spatial import cKDTree

    dists = [cKDTree(w.xy[:, w.ref]).query(w.xy[:, w.ref], k=2)[0][:, 1] for w in windows if len(w) >= 2]
    return float(np.median(np.concatenate(dists))) if dists else 8.0


def _bilateral_splat(
    num: np.ndarray,
    den: np.ndarray,
    image: np.ndarray,
    sigma: float,
    radius: int,
    colour_sigma: float,
    max_entries: int = 1 << 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint bilateral filter of the sparse splat images num, den [H, W] guided by the RGB image.

    The spatial kernel is the normalised Gaussian of cv2.GaussianBlur, so without colour
    differences the result equals the plain blur (up to the kernel's truncation). Each source pixel
    (a pixel with splatted tracks) scatters into its (2 radius + 1)^2 neighbours; the scatters of
    many kernel rows are summed by one ``np.bincount``, at most ``max_entries`` (source, offset)
    pairs at a time. The cost then follows the number of pairs, not the kernel size times the
    image size: a few sparse tracks with a wide kernel cost no more than many with a narrow one.
    """
    h, w = den.shape
    ys, xs = np.nonzero(den)
    if len(ys) == 0:  # no track in this frame: nothing to splat, no colours needed
        return np.zeros_like(den), np.zeros_like(den)
    lab = lab_image(image)
    g = cv2.getGaussianKernel(2 * radius + 1, sigma).ravel()
    out_a = np.zeros(h * w, np.float64)
    out_b = np.zeros(h * w, np.float64)
    src_num, src_den, src_lab = num[ys, xs], den[ys, xs], lab[ys, xs]
    flat_lab = lab.reshape(-1, 3)
    inv = -0.5 / colour_sigma**2
    side = 2 * radius + 1
    rows = max(1, max_entries // (len(ys) * side))  # kernel rows per bincount
    dx = np.arange(-radius, radius + 1)
    for y0 in range(-radius, radius + 1, rows):
        dy = np.arange(y0, min(y0 + rows, radius + 1))
        # [offsets, sources], offsets in row-major kernel order
        oy, ox = np.repeat(dy, side)[:, None], np.tile(dx, len(dy))[:, None]
        ty, tx = ys[None] + oy, xs[None] + ox
        ok = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < w)
        idx = (ty * w + tx)[ok]
        src = np.broadcast_to(np.arange(len(ys)), ok.shape)[ok]
        spatial = np.broadcast_to(g[oy + radius] * g[ox + radius], ok.shape)[ok]
        diff = flat_lab[idx] - src_lab[src]
        wgt = spatial * np.exp(inv * np.einsum("kc,kc->k", diff, diff))
        out_a += np.bincount(idx, wgt * src_num[src], minlength=h * w)
        out_b += np.bincount(idx, wgt * src_den[src], minlength=h * w)
    return out_a.reshape(h, w).astype(np.float32), out_b.reshape(h, w).astype(np.float32)


def coarse_probabilities(
    windows: list[WindowFeatures],
    probs: list[np.ndarray],
    n: int,
    height: int,
    width: int,
    *,
    sigma: float,
    min_weight: float = 0.05,
    guide: np.ndarray | None = None,
    colour_sigma: float | None = None,
) -> np.ndarray:
    """Normalised-convolution splat of per-track probabilities: [N, H, W] float32 in [0, 1].

    With ``guide`` ([N, H, W, 3] uint8 frames) and ``colour_sigma`` (a Lab distance), the splat is
    edge-aware (a joint bilateral filter): a track's weight at a pixel also falls off with the
    colour difference between the pixel and the track's own pixel, so that a track's probability
    does not spread across a colour edge.
    """
    num = np.zeros((n, height, width), np.float32)
    den = np.zeros((n, height, width), np.float32)
    for wf, p in zip(windows, probs):
        for j, t in enumerate(wf.frames):
            v = wf.visible[:, j]
            if not v.any():
                continue
            xy = wf.xy[v, j]
            u, w = pixels_at_tracks(xy, width, height)
            np.add.at(num[t], (w, u), p[v])
            np.add.at(den[t], (w, u), 1.0)
    ksize = int(2 * round(3 * sigma) + 1)
    out = np.zeros_like(num)
    # weight of a lone track at its own position, to express min_weight in track units
    peak = 1.0 / (2 * np.pi * sigma**2)
    bilateral = guide is not None and colour_sigma is not None and colour_sigma > 0
    for t in range(n):
        if bilateral:
            a, b = _bilateral_splat(num[t], den[t], guide[t], sigma, ksize // 2, float(colour_sigma))
        else:
            a = cv2.GaussianBlur(num[t], (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)
            b = cv2.GaussianBlur(den[t], (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)
        ok = b > min_weight * peak
        out[t][ok] = a[ok] / b[ok]
    return np.clip(out, 0.0, 1.0)


def coarse_masks(
    windows: list[WindowFeatures], probs: list[np.ndarray], frames: np.ndarray, cfg: SegmentationConfig
) -> np.ndarray:
    """The coarse probability maps [N, H, W] of classified windows, splatted as the pipeline does
    (``cfg``'s splat width, evidence floor and edge-aware colour width, guided by ``frames``
    [N, H, W, 3] uint8); shared by :func:`segment_video` and the trainer's pixel validation."""
    n, height, width = frames.shape[:3]
    return coarse_probabilities(
        windows, probs, n, height, width,
        sigma=cfg.splat_sigma * window_spacing(windows),  # after thinning, not of all tracks
        min_weight=cfg.min_weight, guide=frames, colour_sigma=cfg.splat_colour_sigma,
    )


def segment_video(
    video: Video,
    tracks: Tracks,
    cameras: Cameras,
    depth: Depth | None,
    cfg: SegmentationConfig | None = None,
    *,
    model: TrajectoryClassifier | None = None,
    backbone: torch.nn.Module | None = None,
) -> Masks:
    """Coarse and refined dynamic masks at the resolution of the cameras (the working resolution)."""
    cfg = cfg or SegmentationConfig()
    n = len(video)
    if tracks.xy.shape[0] != n or len(cameras) != n:
        raise ValueError(f"segment_video: {n} frames but tracks for {tracks.xy.shape[0]} and {len(cameras)} cameras")
    W, H = cameras.width, cameras.height
    frames = video.frames
    if (video.width, video.height) != (W, H):
        frames = np.stack([cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA) for f in frames])
    device = torch.device(cfg.device) if cfg.device else torch.device("cpu")
    if model is None:
        model, feat_cfg, _ = load_classifier(cfg.weights, device)
    else:
        feat_cfg = cfg.features
    if cfg.tracks_per_window is not None:
        feat_cfg = dataclasses.replace(feat_cfg, max_tracks=int(cfg.tracks_per_window))
    if backbone is None:
        backbone = build_backbone(cfg.backbone).to(device)
    sem = semantic_maps(backbone, torch.from_numpy(frames).to(device), stride=feat_cfg.sem_stride).cpu().numpy()
    windows = video_features(tracks, cameras, depth, sem, feat_cfg)
    probs = classify_windows(model, windows, max_tracks=cfg.max_tracks, progress=cfg.progress)
    coarse = coarse_masks(windows, probs, frames, cfg)
    seeds = coarse > cfg.threshold
    segmenter = build_segmenter(cfg.refine)
    if cfg.propagate:
        seeds = seeds | propagate_along_tracks(seeds, tracks, frames, cfg)
    final = refine_masks(frames, seeds, segmenter, cfg.refine, features=sem, progress=cfg.progress)
    if cfg.temporal_vote:
        final = temporal_vote(final, frames, cfg.vote_radius, cfg.vote_share)
    return Masks(coarse=coarse, final=final)


def propagate_along_tracks(
    masks: np.ndarray,  # [N, H, W] bool dynamic masks at the tracks' resolution
    tracks: Tracks,
    frames: np.ndarray,  # [N, H, W, 3] uint8, guides the splat
    cfg: SegmentationConfig | None = None,
) -> np.ndarray:
    """Pixels [N, H, W] bool of the tracks that lie in ``masks`` in at least ``cfg.propagate_share``
    of their visible frames (tracks visible in at least ``cfg.propagate_min_frames`` frames).

    Each such track is dynamic at its positions inside ``masks`` and, with
    ``cfg.propagate_colour_tol``, at those of its other positions whose colour matches its colour
    inside them (all of them without); the dynamic and the other track positions are splatted as
    the coarse masks are (edge-aware, the width following the track spacing) and pixels where
    dynamic positions are the majority are returned.
    """
    cfg = cfg or SegmentationConfig()
    n, h, w = masks.shape
    if tracks.xy.shape[0] != n or frames.shape[:3] != masks.shape:
        raise ValueError(f"propagate_along_tracks: masks {masks.shape}, tracks {tracks.xy.shape[:2]} and frames {frames.shape} disagree")
    vis = tracks.visible
    life = vis.sum(0)
    keep = np.flatnonzero(life >= max(1, cfg.propagate_min_frames))
    if len(keep) < 2 or not masks.any():
        return np.zeros(masks.shape, bool)
    xy = tracks.xy[:, keep]
    v = vis[:, keep]
    inside = masks_at_tracks(masks, xy, v)
    flagged = inside.sum(0) >= cfg.propagate_share * life[keep]
    if not flagged.any():
        return np.zeros(masks.shape, bool)
    tol = cfg.propagate_colour_tol
    dynamic = _matching_frames(frames, xy, v, inside, flagged, tol)
    spacing = track_spacing(Tracks(xy, v))
    if cfg.propagate_comotion is not None:
        # tracks that move with the dynamic ones over their common frames join them, in all their
        # frames or (colour check) in those whose colour matches theirs over the common frames
        common = _comoving(xy, v, dynamic, 2.0 * spacing, cfg.propagate_comotion * max(h, w), cfg.propagate_min_frames)
        dynamic |= _matching_frames(frames, xy, v, common, common.any(0), tol)
    # each track twice: its dynamic positions with probability 1, its other positions with 0
    k = len(keep)
    both_xy = np.transpose(np.concatenate([xy, xy], 1), (1, 0, 2))
    both_vis = np.concatenate([dynamic, v & ~dynamic], 1).T
    wf = WindowFeatures(np.arange(n), 0, np.r_[keep, keep], both_xy, both_vis, np.zeros((2 * k, n, 0), np.float32), np.zeros((2 * k, 0), np.float32))
    prob = coarse_probabilities(
        [wf], [np.r_[np.ones(k), np.zeros(k)].astype(np.float32)], n, h, w,
        sigma=cfg.splat_sigma * spacing,
        min_weight=cfg.min_weight, guide=frames, colour_sigma=cfg.splat_colour_sigma,
    )
    return prob > 0.5


def _matching_frames(frames: np.ndarray, xy: np.ndarray, vis: np.ndarray, inside: np.ndarray, flagged: np.ndarray, tol: float | None) -> np.ndarray:
    """[N, K] visible positions of the ``flagged`` tracks that are ``inside`` or, with a colour
    tolerance ``tol``, whose colour lies within it of the track's median colour inside (all their
    visible positions when ``tol`` is None)."""
    out = vis & flagged[None]
    if tol is not None:
        out &= inside | (_colour_distance_to_masked(frames, xy, inside, flagged) <= tol)
    return out


def _comoving(xy: np.ndarray, vis: np.ndarray, dynamic: np.ndarray, radius: float, tol: float, min_common: int) -> np.ndarray:
    """[N, K] common frames of the tracks with no ``dynamic`` position and a dynamic track they move
    with: within ``radius`` of it in the middle frame of their life, their offset changes by at
    most ``tol`` pixels over at least ``min_common`` frames where it is dynamic (all False for the
    tracks that move with none)."""
    from scipy.spatial import cKDTree

    n, k = vis.shape
    out = np.zeros((n, k), bool)
    life = vis.sum(0)
    free = np.flatnonzero(~dynamic.any(0) & (life >= min_common))
    if len(free) == 0 or not dynamic.any():
        return out
    cum = np.cumsum(vis[:, free], 0)
    ref = np.argmax(cum >= (life[free] + 1) // 2, axis=0)  # middle visible frame of each free track
    for t in range(n):
        ku = free[ref == t]
        kd = np.flatnonzero(dynamic[t])
        if len(ku) == 0 or len(kd) == 0:
            continue
        near = cKDTree(xy[t, kd]).query_ball_point(xy[t, ku], radius)
        a = np.repeat(ku, [len(x) for x in near])
        if len(a) == 0:
            continue
        b = kd[np.concatenate(near).astype(int)]
        common = vis[:, a] & dynamic[:, b]
        rel = xy[:, a] - xy[:, b]
        drift = np.linalg.norm(rel - rel[t][None], axis=-1)
        good = (common.sum(0) >= min_common) & (np.where(common, drift, 0.0).max(0) <= tol)
        np.logical_or.at(out.T, a[good], common[:, good].T)
    return out


def _colour_distance_to_masked(frames: np.ndarray, xy: np.ndarray, inside: np.ndarray, flagged: np.ndarray) -> np.ndarray:
    """[N, K] Lab distance of each track position's pixel to the track's median colour over its
    positions ``inside`` the mask, for the ``flagged`` tracks (inf elsewhere)."""
    n, h, w = frames.shape[:3]
    u, v = pixels_at_tracks(xy, w, h)
    out = np.full(xy.shape[:2], np.inf, np.float32)
    ks = np.flatnonzero(flagged & inside.any(0))
    if len(ks) == 0:
        return out
    col = np.stack([lab_image(frames[t])[v[t, ks], u[t, ks]] for t in range(n)])  # [N, F, 3]
    ins = inside[:, ks]
    ref = np.nanmedian(np.where(ins[..., None], col, np.nan), axis=0)  # [F, 3]
    out[:, ks] = np.linalg.norm(col - ref[None], axis=2)
    return out


def temporal_vote(
    masks: np.ndarray,  # [N, H, W] bool
    frames: np.ndarray,  # [N, H, W, 3] uint8, the same resolution
    radius: int = 4,
    share: float = 0.5,
    *,
    fb_tol_px: float = 1.0,
) -> np.ndarray:
    """A majority vote of each pixel's mask over the frames it can be followed into.

    From every pixel of frame t, the optical flow between consecutive frames is chained up to
    ``radius`` frames forward and backward, as long as the forward and backward flows agree (within
    ``fb_tol_px``: the point is not occluded and the flow is reliable there). The pixel is dynamic
    when at least ``share`` of the frames it reaches (itself included) are dynamic where it lands.
    This fills frames where the masks lost a moving object (its tracks are short-lived), and drops
    isolated false positives that the neighbouring frames do not confirm."""
    from recon.tracks import compute_flow, make_dis

    masks = np.asarray(masks, dtype=bool)
    n, h, w = masks.shape
    if frames.shape[:3] != masks.shape:
        raise ValueError(f"temporal_vote: frames {frames.shape} and masks {masks.shape} disagree")
    if n < 2 or radius < 1:
        return masks.copy()
    dis = make_dis()
    fwd = [compute_flow(frames[t], frames[t + 1], dis=dis) for t in range(n - 1)]
    bwd = [compute_flow(frames[t + 1], frames[t], dis=dis) for t in range(n - 1)]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dyn = masks.astype(np.float32)
    far = 1e3  # off-image samples: large flows that fail the consistency test

    def at(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: float) -> np.ndarray:
        return cv2.remap(img, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)

    out = np.empty_like(masks)
    for t in range(n):
        votes, count = dyn[t].copy(), np.ones((h, w), np.float32)
        for step in (1, -1):
            x, y, ok, s = xx, yy, np.ones((h, w), bool), t
            for _ in range(radius):
                s2 = s + step
                if not 0 <= s2 < n:
                    break
                there, back = (fwd[s], bwd[s]) if step == 1 else (bwd[s2], fwd[s2])
                d = at(there, x, y, far)
                x2, y2 = x + d[..., 0], y + d[..., 1]
                b = at(back, x2, y2, far)
                ok = ok & (np.hypot(d[..., 0] + b[..., 0], d[..., 1] + b[..., 1]) < fb_tol_px)
                x, y, s = x2, y2, s2
                votes += (at(dyn[s], x, y, 0.0) > 0.5) & ok
                count += ok
        out[t] = votes >= share * count
    return out
