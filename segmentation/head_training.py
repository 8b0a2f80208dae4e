"""Training of the mask head (``segmentation.head``), used by ``apps/train_mask_head.py``.

A training sample is one frame with what the masks stage has for it — the frame, its semantic
maps and the coarse probability map of the trajectory classifier, computed by the pipeline's own
code (``segmentation.masks.coarse_evidence``) — and the ground-truth dynamic mask. Two sources:

- generated clips (``recon.synthetic``; seeds disjoint from the classifier's training and
  validation seeds), whose windows are classified as the classifier's pixel validation does;
- DAVIS-style videos with ground-truth masks: geometry (tracks, cameras, depth) from the
  pipeline's stages, cached per video as the mask benchmark caches it.

Samples are cached on disk (one ``.npz`` per clip or video). Training is deterministic for a
configuration and thread count: random crops, flips and a perturbation of the coarse map are
drawn from a seeded generator.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from common.atomic import atomic_save_npz
from segmentation.head import HeadNetConfig, MaskHead, head_inputs
from segmentation.masks import SegmentationConfig
from segmentation.synthdata import SynthDataConfig


@dataclass
class HeadTrainConfig:
    seed: int = 0  # initialisation and batch seed
    steps: int = 1000
    batch: int = 8
    lr: float = 2e-3
    min_lr: float = 2e-5
    warmup: int = 50
    weight_decay: float = 1e-4
    crop: tuple[int, int] = (192, 320)  # training crop (height, width), multiples of 8
    davis_share: float = 0.5  # share of a batch drawn from the videos (when there are any)
    coarse_gamma: float = 0.4  # coarse maps raised to exp(U(-g, g)) (other videos' confidence)
    dice_weight: float = 1.0  # loss = BCE + dice_weight * (1 - soft dice) per frame
    synthetic_clips: int = 120
    synthetic_seed: int = 3_000_000  # disjoint from the classifier's seeds (0.., 1_000_000..)
    synthetic_frames: int = 4  # frames of each clip's window used as samples
    width: int = 427  # working width of the videos
    max_frames: int = 50  # first frames of each video (0 = all)
    threads: int = 2
    cache: str = "out/mask_head_cache"
    out: str = "segmentation/weights/mask_head.pt"
    # new heads see the flow cue (HeadNetConfig's own default, False, reads older weight files)
    network: HeadNetConfig = field(default_factory=lambda: HeadNetConfig(flow_cue=True))
    data: SynthDataConfig = field(default_factory=SynthDataConfig)


@dataclass
class Sample:
    """The frames of one clip or video with their inputs and ground truth (working size)."""

    name: str
    frames: np.ndarray  # [n, H, W, 3] uint8
    sem: np.ndarray  # [n, C, h, w] float16
    coarse: np.ndarray  # [n, H, W] float16
    gt: np.ndarray  # [n, H, W] float16 share of each pixel that is dynamic
    gt_full: np.ndarray | None = None  # [n, H0, W0] bool ground truth at its own size (scoring)
    flow: np.ndarray | None = None  # [n, H, W] float16 flow cue (heads with network.flow_cue)


def _save(path: Path, s: Sample, info: dict[str, Any]) -> None:
    arrays = dict(frames=s.frames, sem=s.sem, coarse=s.coarse, gt=s.gt)
    for k in ("gt_full", "flow"):
        if getattr(s, k) is not None:
            arrays[k] = getattr(s, k)
    atomic_save_npz(path, **arrays, info=np.array(json.dumps(info, sort_keys=True)))


def _load(path: Path, name: str, info: dict[str, Any]) -> Sample | None:
    """The cached sample when it was made with ``info``; None otherwise."""
    if not path.is_file():
        return None
    with np.load(path) as z:
        if json.loads(str(z["info"])) != info:
            return None
        opt = {k: z[k] for k in ("gt_full", "flow") if k in z.files}
        return Sample(name, z["frames"], z["sem"], z["coarse"], z["gt"], **opt)


def _stage_models(seg: SegmentationConfig):
    from segmentation.backbone import build_backbone
    from segmentation.masks import load_classifier, weights_digest

    model, feat_cfg, _ = load_classifier(seg.weights)
    return model, feat_cfg, build_backbone(seg.backbone), weights_digest(seg.weights)


def _area(masks: np.ndarray, width: int, height: int) -> np.ndarray:
    return np.stack(
        [
            cv2.resize(m.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
            for m in masks
        ]
    ).astype(np.float16)


def _flow_key(cfg: HeadTrainConfig) -> dict[str, Any]:
    """The cache key's part for the flow cue (empty without it, so that caches made before it
    stay valid)."""
    return {"flow_cue_unit": cfg.network.flow_cue_unit} if cfg.network.flow_cue else {}


def _flow_cue(cfg: HeadTrainConfig, frames: np.ndarray) -> np.ndarray | None:
    from segmentation.head import flow_cue_maps

    return flow_cue_maps(frames, cfg.network.flow_cue_unit) if cfg.network.flow_cue else None


def synthetic_samples(
    cfg: HeadTrainConfig, seg: SegmentationConfig | None = None, *, progress: bool = True
) -> list[Sample]:
    """Generated clips' windows, classified and splatted as the pipeline does (cached)."""
    from common.config import to_dict
    from recon.synthetic import make_clip
    from segmentation.backbone import semantic_maps
    from segmentation.features import WindowFeatures
    from segmentation.masks import classify_windows, coarse_masks
    from segmentation.synthdata import make_training_window

    seg = seg or SegmentationConfig()
    if cfg.synthetic_clips <= 0:
        return []
    model, feat_cfg, backbone, digest = _stage_models(seg)
    key = {
        "data": to_dict(cfg.data),
        "classifier": digest,
        "frames": cfg.synthetic_frames,
        **_flow_key(cfg),
    }
    folder = Path(cfg.cache) / "synthetic"
    out = []
    for i in tqdm(range(cfg.synthetic_clips), desc="generated clips", disable=not progress):
        seed = cfg.synthetic_seed + i
        info = {**key, "seed": seed}
        path = folder / f"{seed}.npz"
        s = _load(path, str(seed), info)
        if s is None:
            w = make_training_window(seed, cfg.data, feat_cfg, backbone)
            clip = make_clip(
                seed, **{**cfg.data.synthetic, "num_frames": int(w.info["num_frames"])}
            )
            wf = WindowFeatures(
                w.frames, w.ref, np.arange(len(w.label)), w.xy, w.visible, w.traj, w.sem
            )
            coarse = coarse_masks([wf], classify_windows(model, [wf]), clip.video.frames, seg)
            pick = np.asarray(w.frames)[
                np.linspace(0, len(w.frames) - 1, cfg.synthetic_frames).round().astype(int)
            ]
            frames = clip.video.frames[pick]
            sem = semantic_maps(backbone, torch.from_numpy(frames), stride=feat_cfg.sem_stride)
            gt = clip.video.gt_masks[pick]
            flow = _flow_cue(cfg, clip.video.frames)  # each frame with its own neighbours
            s = Sample(
                str(seed),
                frames,
                sem.numpy().astype(np.float16),
                coarse[pick].astype(np.float16),
                gt.astype(np.float16),
                flow=None if flow is None else flow[pick],
            )
            _save(path, s, info)
        out.append(s)
    return out


def video_samples(
    root: str | Path,
    names: list[str],
    cfg: HeadTrainConfig,
    seg: SegmentationConfig | None = None,
    *,
    geometry: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Sample]:
    """DAVIS-layout videos (``root/JPEGImages/480p/NAME``, ``root/Annotations/480p/NAME``) with
    the pipeline's coarse evidence; geometry cached in ``geometry/NAME`` (default
    ``cache/geometry``), in the mask benchmark's layout, so that its cache can be shared."""
    from common.config import to_dict
    from recon.scene_io import load_scene
    from segmentation.benchmark import _geometry
    from segmentation.masks import coarse_evidence

    seg = copy.deepcopy(seg or SegmentationConfig())
    geo_root = Path(geometry) if geometry else Path(cfg.cache) / "geometry"
    if not names:
        return {}
    model, seg.features, backbone, digest = _stage_models(seg)
    out = {}
    for name in tqdm(names, desc="videos", disable=not progress):
        info = {
            "classifier": digest,
            "width": cfg.width,
            "max_frames": cfg.max_frames,
            "segmentation": to_dict(seg),
            "root": str(Path(root).resolve()),
            **_flow_key(cfg),
        }
        info["segmentation"].pop("head")  # the head's own settings do not change its inputs
        path = Path(cfg.cache) / "videos" / f"{name}.npz"
        s = _load(path, name, info)
        if s is None:
            video = load_scene(
                root, sequence=name, width=cfg.width, max_frames=cfg.max_frames
            ).video
            gt_full = video.masks_for_scoring
            if gt_full is None:
                raise SystemExit(f"{name}: no ground-truth masks under {root}/Annotations/480p/")
            tracks, cameras, depth, _ = _geometry(video, geo_root / name, False)
            ev = coarse_evidence(video, tracks, cameras, depth, seg, model=model, backbone=backbone)
            H, W = ev.coarse.shape[1:]
            s = Sample(
                name,
                ev.frames,
                ev.sem.astype(np.float16),
                ev.coarse.astype(np.float16),
                _area(gt_full, W, H),
                gt_full.astype(bool),
                _flow_cue(cfg, ev.frames),
            )
            _save(path, s, info)
        out[name] = s
    return out


# ----------------------------------------------------------------------------- training


def _batch(
    pool: list[tuple[Sample, int]], rng: np.random.Generator, cfg: HeadTrainConfig, stride: int
) -> tuple[torch.Tensor, ...]:
    """Random crops (aligned to the semantic maps' cells) and flips of the drawn frames."""
    ch, cw = cfg.crop
    sems, frames, coarse, gts, flows = [], [], [], [], []
    for s, j in pool:
        H, W = s.coarse.shape[1:]
        ch_, cw_ = min(ch, H // stride * stride), min(cw, W // stride * stride)
        a = int(rng.integers(0, (H - ch_) // stride + 1))
        b = int(rng.integers(0, (W - cw_) // stride + 1))
        y0, x0 = a * stride, b * stride
        sem = s.sem[j, :, a : a + ch_ // stride, b : b + cw_ // stride]
        fr = s.frames[j, y0 : y0 + ch_, x0 : x0 + cw_]
        co = s.coarse[j, y0 : y0 + ch_, x0 : x0 + cw_].astype(np.float32)
        gt = s.gt[j, y0 : y0 + ch_, x0 : x0 + cw_].astype(np.float32)
        co = np.clip(co, 0, 1) ** math.exp(rng.uniform(-cfg.coarse_gamma, cfg.coarse_gamma))
        fl = None
        if cfg.network.flow_cue:
            if s.flow is None:
                raise ValueError(f"sample {s.name} has no flow cue (its cache predates it)")
            fl = s.flow[j, y0 : y0 + ch_, x0 : x0 + cw_].astype(np.float32)
        if rng.random() < 0.5:
            sem, fr, co, gt = sem[..., ::-1], fr[:, ::-1], co[:, ::-1], gt[:, ::-1]
            fl = None if fl is None else fl[:, ::-1]
        sems.append(sem.astype(np.float32))
        frames.append(fr)
        coarse.append(co)
        gts.append(gt)
        flows.append(fl)
    x = head_inputs(
        np.stack(frames),
        np.stack(sems),
        np.stack(coarse),
        flow=np.stack(flows) if cfg.network.flow_cue else None,
    )
    return x, torch.from_numpy(np.ascontiguousarray(np.stack(gts)))[:, None]


def head_loss(logits: torch.Tensor, gt: torch.Tensor, dice_weight: float) -> torch.Tensor:
    """BCE + dice_weight * (1 - soft dice), per frame, against the ground truth at the logits'
    size (area-averaged)."""
    target = F.adaptive_avg_pool2d(gt, logits.shape[-2:])
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum((1, 2, 3))
    dice = (2 * inter + 1.0) / (p.sum((1, 2, 3)) + target.sum((1, 2, 3)) + 1.0)
    return bce + dice_weight * (1.0 - dice).mean()


def _lr_at(step: int, cfg: HeadTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * t))


def train_head(
    cfg: HeadTrainConfig,
    synthetic: list[Sample],
    videos: list[Sample],
    *,
    progress: bool = True,
) -> tuple[MaskHead, dict[str, Any]]:
    """Train a head from scratch on the frames of ``synthetic`` and ``videos``; returns the head (in
    eval mode) and the training record."""
    if not synthetic and not videos:
        raise ValueError("train_head: no training samples")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 11])
    head = MaskHead(cfg.network)
    stride = 8
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    share = cfg.davis_share if (videos and synthetic) else (1.0 if videos else 0.0)
    history = []
    t0 = time.process_time()
    head.train()
    for step in tqdm(range(cfg.steps), desc="mask head", disable=not progress, leave=False):
        pool = []
        for _ in range(cfg.batch):
            src = videos if rng.random() < share else synthetic
            s = src[int(rng.integers(len(src)))]
            pool.append((s, int(rng.integers(len(s.frames)))))
        x, gt = _batch(pool, rng, cfg, stride)
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, cfg)
        loss = head_loss(head(*x), gt, cfg.dice_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            history.append({"step": step, "loss": loss.item()})
    head.eval()
    record = {
        "steps": cfg.steps,
        "synthetic_frames": int(sum(len(s.frames) for s in synthetic)),
        "videos": [s.name for s in videos],
        "video_frames": int(sum(len(s.frames) for s in videos)),
        "cpu_s": time.process_time() - t0,
        "history": history,
    }
    return head, record


# ----------------------------------------------------------------------------- scoring


def score_masks(s: Sample, masks: np.ndarray) -> dict[str, float]:
    """DESIGN.md mask metrics (percent) of [n, H, W] bool masks against the sample's ground truth
    at its own resolution."""
    from segmentation.benchmark import upsample_masks
    from segmentation.metrics import sequence_metrics

    if s.gt_full is None:
        raise ValueError(f"{s.name}: no full-resolution ground truth to score against")
    H0, W0 = s.gt_full.shape[1:]
    return sequence_metrics(upsample_masks(masks, W0, H0), s.gt_full)


def sample_masks(
    s: Sample, seg: SegmentationConfig, head: MaskHead | None, *, refine: bool = False
) -> np.ndarray:
    """The final masks the masks stage gives for a sample: the head's (then Algorithm 1 on them
    with ``refine``), or Algorithm 1 on the coarse masks when ``head`` is None."""
    from segmentation.masks import CoarseEvidence, final_masks

    cfg = copy.deepcopy(seg)
    cfg.head.enabled = head is not None
    cfg.head.then_refine = refine
    ev = CoarseEvidence(
        s.frames, s.sem.astype(np.float32), s.coarse.astype(np.float32), flow=s.flow
    )
    return final_masks(ev, cfg, head=head)


def leave_one_out(
    cfg: HeadTrainConfig,
    synthetic: list[Sample],
    videos: dict[str, Sample],
    seg: SegmentationConfig | None = None,
    *,
    refine: bool = True,
    folds: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Each video scored with a head trained on the generated clips and the *other* videos
    (``loo``), and with one trained on the generated clips alone (``synthetic``); beside them the
    coarse masks and Algorithm 1 on them (the masks without a head). With ``refine`` also each
    head followed by Algorithm 1 (``*+refine``). With ``folds``, each video's head is written to
    ``folds/NAME.pt`` (and the synthetic-only one to ``folds/synthetic.pt``), so that other
    benchmarks can use the head that never saw the video. Returns per-video and mean metrics."""
    from segmentation.head import save_head
    from segmentation.metrics import mean_metrics

    seg = seg or SegmentationConfig()
    per: dict[str, dict[str, Any]] = {name: {} for name in videos}
    synth_head, synth_rec = (
        train_head(cfg, synthetic, [], progress=progress)
        if synthetic
        else (
            None,
            None,
        )
    )
    if folds is not None and synth_head is not None:
        save_head(Path(folds) / "synthetic.pt", synth_head, synth_rec)
    names = list(videos)
    for name in tqdm(names, desc="leave one out", disable=not progress):
        s = videos[name]
        r = per[name]
        r["coarse"] = score_masks(s, s.coarse.astype(np.float32) > seg.threshold)
        r["refined"] = score_masks(s, sample_masks(s, seg, None))
        others = [videos[o] for o in names if o != name]
        head, rec = train_head(cfg, synthetic, others, progress=False)
        if folds is not None:
            save_head(Path(folds) / f"{name}.pt", head, rec)
        r["loo"] = score_masks(s, sample_masks(s, seg, head))
        r["loo_cpu_s"] = rec["cpu_s"]
        if refine:
            r["loo+refine"] = score_masks(s, sample_masks(s, seg, head, refine=True))
        if synth_head is not None:
            r["synthetic"] = score_masks(s, sample_masks(s, seg, synth_head))
            if refine:
                r["synthetic+refine"] = score_masks(
                    s, sample_masks(s, seg, synth_head, refine=True)
                )
        if progress:
            tqdm.write(
                f"{name:16s} "
                + "  ".join(f"{k} {v['iou']:.1f}" for k, v in r.items() if isinstance(v, dict))
            )
    variants = [k for k in per[names[0]] if isinstance(per[names[0]][k], dict)]
    mean = {k: mean_metrics({n: per[n][k] for n in names}) for k in variants}
    return {"mean": mean, "sequences": per, "synthetic_training": synth_rec}
