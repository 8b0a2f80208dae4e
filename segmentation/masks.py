"""Dynamic masks of a video: track probabilities -> coarse masks -> point-query refinement.

    masks = segment_video(video, tracks, cameras, depth, SegmentationConfig())
    masks.coarse  # [N, H, W] float32 probability that a pixel is dynamic
    masks.final   # [N, H, W] bool after refinement

Coarse masks: every track of every window is classified by the trajectory classifier; its
probability (the mean over the windows that classified it) is splatted at its positions in those
windows' frames and up to ``carry_frames`` frames beyond them, with a Gaussian whose width follows
the track spacing, and normalised by the splatted weights (normalised convolution), so that the
map interpolates between tracks. A window classifies a few thousand of the clip's tracks; carried,
a frame holds the decisions of the tracks of the neighbouring windows as well, and a few wrong
decisions weigh less among them. The splat is edge-aware (a joint bilateral filter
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

from recon.tracks import pixels_at_tracks
from recon.types import Cameras, Depth, Masks, Tracks, Video
from segmentation.backbone import BackboneConfig, build_backbone, semantic_maps
from segmentation.features import FeatureConfig, WindowFeatures, window_features, window_starts
from segmentation.head import (
    HeadConfig,
    MaskHead,
    head_weights_path,
    load_head,
    predict_masks,
    supported_regions,
)
from segmentation.network import NetworkConfig, TrajectoryClassifier
from segmentation.refine import (
    RefineConfig,
    build_segmenter,
    lab_image,
    refine_mask_sets,
    refine_masks,
)

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "segmenter.pt"


@dataclass
class SegmentationConfig:
    weights: str | None = (
        None  # classifier weights; None = the ones shipped in segmentation/weights/
    )
    threshold: float = 0.7  # α: tracks / pixels above this probability are dynamic
    splat_sigma: float = 0.7  # Gaussian splat width, as a share of the track spacing
    min_weight: float = 0.05  # pixels with less splatted weight than this have no evidence (p = 0)
    # edge-aware splat: a track's weight also falls off with the Lab colour difference between it
    # and the pixel, with this width (chosen on synthetic validation clips); None = plain Gaussian
    splat_colour_sigma: float | None = 8.0
    # a classified track's probability (the mean over the windows that classified it) is also
    # splatted where the track is visible up to this many frames before and after them, so that
    # each frame holds the decisions of every track it shows; 0 = only in the track's windows
    carry_frames: int = 10
    max_tracks: int = 4096  # tracks per classifier call (larger windows are split)
    tracks_per_window: int | None = (
        None  # tracks classified per window; None = the weights' feature setting
    )
    device: str | None = None  # torch device for the classifier and backbone; None = cpu
    features: FeatureConfig = field(default_factory=FeatureConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    head: HeadConfig = field(default_factory=HeadConfig)


def save_classifier(
    path: str | Path, model: TrajectoryClassifier, features: FeatureConfig, info: dict[str, Any]
) -> None:
    """Write weights + the configs they were trained with (atomic)."""
    from common.atomic import atomic_path
    from common.config import to_dict

    state = {
        k: v.detach().cpu().half() if v.is_floating_point() else v
        for k, v in model.state_dict().items()
    }
    payload = {
        "state_dict": state,
        "network": to_dict(model.cfg),
        "features": to_dict(features),
        "info": info,
    }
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


def load_classifier(
    path: str | Path | None = None, device: str | torch.device | None = None
) -> tuple[TrajectoryClassifier, FeatureConfig, dict]:
    """Load weights written by :func:`save_classifier`; returns (model in eval mode, feature config,
    info)."""
    from common.config import build_config

    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"classifier weights {path} do not exist; train them with "
            "`python apps/train_segmenter.py` or set segmentation.weights to a trained file"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors come in many types
        raise ValueError(
            f"{path} is not a trajectory-classifier file ({e}); "
            "retrain or point segmentation.weights elsewhere"
        ) from e
    try:
        net_cfg = build_config(NetworkConfig, payload["network"])
        feat_cfg = build_config(FeatureConfig, payload["features"])
        model = TrajectoryClassifier(net_cfg)
        model.load_state_dict(
            {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
        )
    except (KeyError, RuntimeError, ValueError) as e:
        raise ValueError(
            f"{path} is not a trajectory-classifier file ({e}); "
            "retrain or point segmentation.weights elsewhere"
        ) from e
    model.eval()
    if device is not None:
        model.to(device)
    return model, feat_cfg, dict(payload.get("info", {}))


@torch.no_grad()
def classify_windows(
    model: TrajectoryClassifier,
    windows: list[WindowFeatures],
    *,
    max_tracks: int = 4096,
    progress: bool = False,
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
    """Median nearest-neighbour distance of the classified tracks in their reference frames
    (pixels)."""
    from scipy.spatial import cKDTree

    dists = [
        cKDTree(w.xy[:, w.ref]).query(w.xy[:, w.ref], k=2)[0][:, 1] for w in windows if len(w) >= 2
    ]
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


@dataclass
class TrackSplats:
    """Where tracks' probabilities are splatted: the frames [T], the tracks' positions [K, T, 2]
    and visibility [K, T] in them (a window's tracks in its frames, or carried further)."""

    frames: np.ndarray
    xy: np.ndarray
    visible: np.ndarray


def carried_splats(
    windows: list[WindowFeatures], probs: list[np.ndarray], tracks: Tracks, frames: int
) -> tuple[list[TrackSplats], list[np.ndarray]]:
    """Every classified track once, with its mean probability over the windows that classified it,
    at its positions from ``frames`` frames before its first window to ``frames`` frames after its
    last (where the track is visible). Grouped by the window in which a track was first
    classified."""
    n, m = tracks.visible.shape
    total = np.zeros(m, np.float64)
    count = np.zeros(m, np.int64)
    first = np.full(m, n, np.int64)
    last = np.full(m, -1, np.int64)
    owner = np.full(m, -1, np.int64)
    for k, (wf, p) in enumerate(zip(windows, probs)):
        ids = wf.track_ids
        np.add.at(total, ids, p)
        np.add.at(count, ids, 1)
        np.minimum.at(first, ids, int(wf.frames[0]))
        np.maximum.at(last, ids, int(wf.frames[-1]))
        owner[ids[owner[ids] < 0]] = k
    splats, out = [], []
    order = np.argsort(owner, kind="stable")  # each window's tracks together, ascending ids
    bounds = np.searchsorted(owner[order], np.arange(len(windows) + 1))
    for k in range(len(windows)):
        ids = order[bounds[k] : bounds[k + 1]]
        if len(ids) == 0:
            continue
        a = max(0, int(first[ids].min()) - frames)
        b = min(n, int(last[ids].max()) + 1 + frames)
        span = np.arange(a, b)
        inside = (span[None] >= first[ids, None] - frames) & (
            span[None] <= last[ids, None] + frames
        )
        splats.append(
            TrackSplats(
                span,
                np.ascontiguousarray(tracks.xy[a:b, ids].transpose(1, 0, 2)),
                tracks.visible[a:b, ids].T & inside,
            )
        )
        out.append((total[ids] / count[ids]).astype(np.float32))
    return splats, out


def coarse_probabilities(
    windows: list[WindowFeatures] | list[TrackSplats],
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

    ``windows``: classified windows, or :func:`carried_splats`; ``probs``: a probability per track
    of each.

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
            a, b = _bilateral_splat(
                num[t], den[t], guide[t], sigma, ksize // 2, float(colour_sigma)
            )
        else:
            a = cv2.GaussianBlur(num[t], (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)
            b = cv2.GaussianBlur(den[t], (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)
        ok = b > min_weight * peak
        out[t][ok] = a[ok] / b[ok]
    return np.clip(out, 0.0, 1.0)


def coarse_masks(
    windows: list[WindowFeatures],
    probs: list[np.ndarray],
    frames: np.ndarray,
    cfg: SegmentationConfig,
    tracks: Tracks | None = None,
) -> np.ndarray:
    """The coarse probability maps [N, H, W] of classified windows, splatted as the pipeline does
    (``cfg``'s splat width, evidence floor and edge-aware colour width, guided by ``frames``
    [N, H, W, 3] uint8; with the clip's ``tracks``, each track's probability carried
    ``cfg.carry_frames`` beyond its windows); shared by :func:`segment_video` and the trainers'
    validation on single windows (no tracks: no carrying)."""
    n, height, width = frames.shape[:3]
    splats, values = (
        carried_splats(windows, probs, tracks, cfg.carry_frames)
        if tracks is not None and cfg.carry_frames > 0
        else (windows, probs)
    )
    return coarse_probabilities(
        splats,
        values,
        n,
        height,
        width,
        sigma=cfg.splat_sigma * window_spacing(windows),  # after thinning, not of all tracks
        min_weight=cfg.min_weight,
        guide=frames,
        colour_sigma=cfg.splat_colour_sigma,
    )


@dataclass
class CoarseEvidence:
    """What the masks stage computes before any refinement, at the working resolution."""

    frames: np.ndarray  # [N, H, W, 3] uint8
    sem: np.ndarray  # [N, C, h, w] float32 semantic maps (stride ``features.sem_stride``)
    coarse: np.ndarray  # [N, H, W] float32 splatted track probabilities
    flow: np.ndarray | None = None  # [N, H, W] the head's flow cue when known (else made for it)


def coarse_evidence(
    video: Video,
    tracks: Tracks,
    cameras: Cameras,
    depth: Depth | None,
    cfg: SegmentationConfig | None = None,
    *,
    model: TrajectoryClassifier | None = None,
    backbone: torch.nn.Module | None = None,
    progress: bool = False,
) -> CoarseEvidence:
    """Frames at the resolution of the cameras, their semantic maps and the coarse probability
    maps of the classified tracks (shared by :func:`segment_video` and the mask head's
    training)."""
    cfg = cfg or SegmentationConfig()
    n = len(video)
    if tracks.xy.shape[0] != n or len(cameras) != n:
        raise ValueError(
            f"segment_video: {n} frames but tracks for "
            f"{tracks.xy.shape[0]} and {len(cameras)} cameras"
        )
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
    sem = (
        semantic_maps(backbone, torch.from_numpy(frames).to(device), stride=feat_cfg.sem_stride)
        .cpu()
        .numpy()
    )
    # window by window: a window's feature trajectories are dropped once it is classified (the
    # splat needs only its tracks' positions), so that a long clip does not hold them all
    windows, probs = [], []
    starts = window_starts(n, feat_cfg.window, feat_cfg.stride)
    for start in tqdm(starts, desc="classify", disable=not progress, leave=False):
        wf = window_features(tracks, cameras, depth, sem, start, feat_cfg)
        probs += classify_windows(model, [wf], max_tracks=cfg.max_tracks)
        windows.append(positions_only(wf))
    return CoarseEvidence(frames, sem, coarse_masks(windows, probs, frames, cfg, tracks))


def positions_only(wf: WindowFeatures) -> WindowFeatures:
    """The window without its feature trajectories and semantic components (zero channels)."""
    k, t = wf.visible.shape
    return dataclasses.replace(
        wf, traj=np.zeros((k, t, 0), np.float32), sem=np.zeros((k, 0), np.float32)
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
    head: MaskHead | None = None,
    progress: bool = False,
) -> Masks:
    """Coarse and final dynamic masks at the resolution of the cameras (the working resolution).

    The final masks are the mask head's (``segmentation.head``) when its weights exist (or
    ``head`` is given), else Algorithm 1 on the coarse masks."""
    cfg = cfg or SegmentationConfig()
    ev = coarse_evidence(
        video, tracks, cameras, depth, cfg, model=model, backbone=backbone, progress=progress
    )
    # with a head, also what moves against the cameras (Algorithm 1 on the coarse masks) for the
    # checks that look at it (the pipeline's frame-filling-object warning): the head keeps only
    # what looks like an object
    final, motion = _final_and_motion(
        ev, cfg, _resolve_head(cfg, head), motion=True, progress=progress
    )
    return Masks(coarse=ev.coarse, final=final, motion=motion)


def final_masks(
    ev: CoarseEvidence,
    cfg: SegmentationConfig,
    *,
    head: MaskHead | None = None,
    progress: bool = False,
) -> np.ndarray:
    """[N, H, W] bool dynamic masks from the coarse evidence: the mask head's probability above
    its threshold, less the regions that the coarse mask does not support (``head.min_support``),
    then Algorithm 1 on it with ``head.then_refine``; or Algorithm 1 on the coarse masks when the
    head is off or has no weights."""
    return _final_and_motion(ev, cfg, _resolve_head(cfg, head), motion=False, progress=progress)[0]


def _resolve_head(cfg: SegmentationConfig, head: MaskHead | None) -> MaskHead | None:
    """``head``, else the configured head (None when it is off, or when the shipped weights do not
    exist; weights that are named must exist)."""
    if head is not None or not cfg.head.enabled:
        return head
    path = head_weights_path(cfg.head)
    if not path.is_file() and cfg.head.weights is None:
        return None
    return load_head(path, torch.device(cfg.device) if cfg.device else None)[0]


def _final_and_motion(
    ev: CoarseEvidence,
    cfg: SegmentationConfig,
    head: MaskHead | None,
    *,
    motion: bool,
    progress: bool,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The final masks, and with ``motion`` and a head Algorithm 1 on the coarse masks too (None
    without a head: the final masks are those). Algorithm 1 sets each frame's image once for
    both."""
    segmenter = build_segmenter(cfg.refine)
    plain = ev.coarse > cfg.threshold
    if head is None:
        final = refine_masks(
            ev.frames, plain, segmenter, cfg.refine, features=ev.sem, progress=progress
        )
        return final, None
    seeds = predict_masks(head, ev.frames, ev.sem, ev.coarse, flow=ev.flow) > cfg.head.threshold
    if cfg.head.min_support is not None:
        seeds = np.stack(
            [supported_regions(m, c, cfg.head.min_support) for m, c in zip(seeds, plain)]
        )
    sets = ([seeds] if cfg.head.then_refine else []) + ([plain] if motion else [])
    refined = refine_mask_sets(
        ev.frames, sets, segmenter, cfg.refine, features=ev.sem, progress=progress
    )
    final = refined.pop(0) if cfg.head.then_refine else seeds
    return final, refined[0] if motion else None
