"""Mask benchmark on DAVIS:
``python apps/benchmark.py masks --davis-root ROOT [--sequences a,b] --out DIR``.

For each sequence: the geometry (tracks, cameras, depth) is computed at the working width (427 px)
and cached under ``DIR/geometry/<seq>/``; the dynamic masks are computed from it with the default
configuration; the classical baseline (``segmentation.baseline``) runs on the same frames. All
masks are scored at the ground-truth resolution with the definitions of DESIGN.md.

Writes ``DIR/results.json``::

    {"mean": {"coarse": M, "refined": M, "baseline": M},
     "sequences": {name: {"coarse": M, "refined": M, "baseline": M, ...}}}

with ``M = {"acc", "iou", "pre", "rec"}`` in percent, plus timings, ``DIR/report.md`` (a table)
and overlay images ``DIR/overlays/<seq>_<frame>.jpg``.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.atomic import atomic_save_npz, atomic_write_image, atomic_write_json, atomic_write_text
from common.config import add_config_arguments, load_config, save_config
from segmentation.baseline import BaselineConfig, baseline_masks
from segmentation.head import add_head_folds_argument, fold_head
from segmentation.masks import SegmentationConfig, segment_video
from segmentation.metrics import METRICS, mean_metrics, sequence_metrics


@dataclass
class MaskBenchmarkConfig:
    width: int = 427  # working width
    max_frames: int = 0  # 0 = all frames of each sequence
    overlays: int = 3  # overlay images per sequence
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--davis-root",
        default=os.environ.get("DAVIS_ROOT"),
        help="DAVIS root (JPEGImages/480p/<seq>); default $DAVIS_ROOT",
    )
    p.add_argument("--sequences", default="", help="comma-separated sequence names (default: all)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--geometry",
        default=None,
        help="folder caching tracks/cameras/depth per sequence (default OUT/geometry)",
    )
    add_head_folds_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_config_arguments(p)


# ----------------------------------------------------------------------------- geometry


def _cached(path: Path, key: str, times: dict[str, float], load, compute, save):
    """``load(path)`` when the file exists, else ``compute()`` (timed into ``times[key]``) and
    ``save``."""
    if path.exists():
        return load(path)
    t0 = time.process_time()
    value = compute()
    times[key] = time.process_time() - t0
    save(path, value)
    return value


def _load_npz(path: Path, cls, *names: str):
    with np.load(path) as z:
        return cls(*(z[n] for n in names))


def _geometry(video, folder: Path, progress: bool) -> tuple[Any, Any, Any, dict[str, float]]:
    """Tracks, cameras and depth of a video, computed once and cached in ``folder``."""
    from recon.sfm import estimate_cameras
    from recon.tracks import compute_tracks
    from recon.types import Cameras, Depth, Tracks

    times: dict[str, float] = {}
    folder.mkdir(parents=True, exist_ok=True)
    tracks = _cached(
        folder / "tracks.npz",
        "tracks_cpu_s",
        times,
        lambda p: _load_npz(p, Tracks, "xy", "visible"),
        lambda: compute_tracks(video.frames, progress=progress),
        lambda p, t: atomic_save_npz(p, xy=t.xy, visible=t.visible),
    )
    cameras = _cached(
        folder / "cameras.json",
        "cameras_cpu_s",
        times,
        Cameras.load,
        lambda: estimate_cameras(video, progress=progress, tracks=tracks)[0],
        lambda p, c: c.save(p),
    )
    _check_cached(
        folder, video, tracks, cameras, None
    )  # before depth is computed from these cameras
    try:
        from recon.depth import estimate_depth
    except ImportError:  # the depth stage is optional for the features
        return tracks, cameras, None, times
    depth = _cached(
        folder / "depth.npz",
        "depth_cpu_s",
        times,
        lambda p: _load_npz(p, Depth, "depth", "confidence"),
        lambda: estimate_depth(video.frames, cameras, None),
        lambda p, d: atomic_save_npz(p, depth=d.depth, confidence=d.confidence),
    )
    _check_cached(folder, video, tracks, cameras, depth)  # a cached depth file of its own
    return tracks, cameras, depth, times


def _check_cached(folder: Path, video, tracks, cameras, depth) -> None:
    """Refuse geometry cached for other frames or another working size (a changed max_frames or
    width)."""
    n, size = len(video), (video.width, video.height)
    got_n = {tracks.xy.shape[0], len(cameras)} | (
        {len(depth.depth)} if depth is not None else set()
    )
    got_size = {(cameras.width, cameras.height)} | (
        {(depth.depth.shape[2], depth.depth.shape[1])} if depth is not None else set()
    )
    if got_n != {n} or got_size != {size}:
        raise SystemExit(
            f"{folder}: the cached geometry is for {sorted(got_n)} frames "
            f"at {sorted(got_size)} px, but the sequence now has {n} frames "
            f"at {size[0]}x{size[1]} px; delete {folder} (or pass another --geometry folder) "
            "to recompute it, or use the max_frames and width it was computed with"
        )


# ----------------------------------------------------------------------------- scoring helpers


def upsample_masks(masks: np.ndarray, width: int, height: int) -> np.ndarray:
    """[N, h, w] bool or float in [0, 1] -> [N, height, width] bool (bilinear, then > 0.5)."""
    out = np.zeros((len(masks), height, width), bool)
    for i, m in enumerate(masks):
        out[i] = (
            cv2.resize(m.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR) > 0.5
        )
    return out


def overlay(frame: np.ndarray, pred: np.ndarray, gt: np.ndarray | None) -> np.ndarray:
    """Prediction tinted red, ground-truth outline in green: [H, W, 3] uint8."""
    img = frame.astype(np.float32).copy()
    img[pred] = 0.5 * img[pred] + 0.5 * np.array([255.0, 0.0, 0.0])
    img = img.astype(np.uint8)
    if gt is not None:
        contours, _ = cv2.findContours(gt.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 255, 0), 2)
    return img


def _fmt(m: dict[str, float]) -> str:
    return " | ".join(f"{m[k]:.1f}" for k in METRICS)


def write_mask_report(path: Path, results: dict[str, Any]) -> None:
    lines = [
        "# Dynamic-mask benchmark",
        "",
        "Metrics per DESIGN.md (per frame at the ground-truth resolution, "
        "mean over frames, then sequences; percent).",
        "`coarse` = track probabilities above α, "
        "`refined` = after Algorithm 1, `baseline` = homography-residual cue.",
        "",
        "| sequence | frames | coarse Acc | IoU | Pre | Rec | refined Acc | IoU | "
        "Pre | Rec | baseline Acc | IoU | Pre | Rec | masks CPU-s / 50 frames |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["sequences"].items():
        lines.append(
            f"| {name} | {r['frames']} | {_fmt(r['coarse'])} | {_fmt(r['refined'])} | "
            f"{_fmt(r['baseline'])} | {r['masks_cpu_s_per_50']:.1f} |"
        )
    m = results["mean"]
    lines.append(
        f"| **mean** | | {_fmt(m['coarse'])} | {_fmt(m['refined'])} | "
        f"{_fmt(m['baseline'])} | {results['masks_cpu_s_per_50_mean']:.1f} |"
    )
    lines += ["", f"Geometry: {results['geometry_note']}", ""]
    if results.get("overlays"):
        lines += ["## Overlays (red = refined mask, green = ground-truth outline)", ""]
        lines += [f"![{p}]({p})" for p in results["overlays"]]
    atomic_write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- run


def davis_sequences(root: Path, sequences: str = "") -> list[str]:
    """The comma-separated ``sequences`` of a DAVIS root (all of them when empty); exits with a
    message when the root or a sequence is missing."""
    seq_dir = Path(root) / "JPEGImages" / "480p"
    if not seq_dir.is_dir():
        raise SystemExit(
            f"{seq_dir} does not exist; --davis-root must hold JPEGImages/480p/<sequence>/"
        )
    names = [s for s in sequences.split(",") if s] or sorted(
        p.name for p in seq_dir.iterdir() if p.is_dir()
    )
    missing = [s for s in names if not (seq_dir / s).is_dir()]
    if missing:
        raise SystemExit(f"sequences {missing} are not in {seq_dir}")
    return names


def run(args: argparse.Namespace) -> None:
    from recon.scene_io import load_scene

    if not args.davis_root:
        raise SystemExit("masks benchmark: pass --davis-root ROOT or set DAVIS_ROOT")
    root = Path(args.davis_root)
    names = davis_sequences(root, args.sequences)
    # every sequence's head exists before any work starts
    heads = {n: fold_head(args.head_folds, n) for n in names} if args.head_folds else {}
    cfg = load_config(MaskBenchmarkConfig, args.config, args.overrides)
    progress = not args.quiet
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    geo_root = Path(args.geometry) if args.geometry else out / "geometry"

    from segmentation.backbone import build_backbone
    from segmentation.masks import load_classifier

    model, feat_cfg, _ = load_classifier(cfg.segmentation.weights)
    cfg.segmentation.features = feat_cfg
    backbone = build_backbone(cfg.segmentation.backbone)

    results: dict[str, Any] = {"sequences": {}, "overlays": []}
    for name in names:
        scene = load_scene(root, sequence=name, width=cfg.width, max_frames=cfg.max_frames)
        video = scene.video
        gt = video.masks_for_scoring
        if gt is None:
            raise SystemExit(
                f"{name}: no ground-truth masks under {root / 'Annotations' / '480p' / name}"
            )
        H0, W0 = gt.shape[1:]
        tracks, cameras, depth, geo_times = _geometry(video, geo_root / name, progress)
        seg_cfg = cfg.segmentation
        if heads:
            seg_cfg = copy.deepcopy(seg_cfg)
            seg_cfg.head.weights = str(heads[name])
        t0 = time.process_time()
        masks = segment_video(
            video, tracks, cameras, depth, seg_cfg, model=model, backbone=backbone
        )
        masks_cpu = time.process_time() - t0
        t0 = time.process_time()
        base = baseline_masks(video.frames, cfg.baseline, progress=False)
        base_cpu = time.process_time() - t0
        coarse_full = upsample_masks(masks.coarse > cfg.segmentation.threshold, W0, H0)
        final_full = upsample_masks(masks.final, W0, H0)
        base_full = upsample_masks(base, W0, H0)
        n = len(video)
        r = {
            "frames": n,
            "coarse": sequence_metrics(coarse_full, gt),
            "refined": sequence_metrics(final_full, gt),
            "baseline": sequence_metrics(base_full, gt),
            "masks_cpu_s": masks_cpu,
            "masks_cpu_s_per_50": masks_cpu * 50.0 / n,
            "baseline_cpu_s": base_cpu,
            "camera_path": cameras.info.get("path"),
            "depth": depth is not None,
            **geo_times,
        }
        results["sequences"][name] = r
        if progress:
            print(
                f"{name:16s} refined {_fmt(r['refined'])}  coarse {_fmt(r['coarse'])}  "
                f"baseline {_fmt(r['baseline'])}  {r['masks_cpu_s_per_50']:.1f} CPU-s/50f",
                flush=True,
            )
        # overlays at the ground-truth resolution
        frames_full = None
        for j in np.linspace(0, n - 1, cfg.overlays).astype(int) if cfg.overlays > 0 else []:
            if frames_full is None:
                frames_full = load_scene(
                    root, sequence=name, width=0, max_frames=cfg.max_frames
                ).video.frames
            rel = f"overlays/{name}_{int(j):05d}.jpg"
            atomic_write_image(out / rel, overlay(frames_full[j], final_full[j], gt[j]))
            results["overlays"].append(rel)
        # the masks themselves, for inspection
        atomic_save_npz(
            out / "masks" / f"{name}.npz",
            coarse=(masks.coarse * 255).astype(np.uint8),
            final=masks.final,
            baseline=base,
        )
    seqs = results["sequences"]
    results["mean"] = {
        k: mean_metrics({s: v[k] for s, v in seqs.items()})
        for k in ("coarse", "refined", "baseline")
    }
    results["masks_cpu_s_per_50_mean"] = float(
        np.mean([v["masks_cpu_s_per_50"] for v in seqs.values()])
    )
    results["geometry_note"] = (
        "tracks recon.tracks.compute_tracks, cameras recon.sfm.estimate_cameras, depth "
        + (
            "recon.depth.estimate_depth"
            if any(v["depth"] for v in seqs.values())
            else "not available (features without depth)"
        )
    )
    atomic_write_json(out / "results.json", results)
    write_mask_report(out / "report.md", results)
    m = results["mean"]
    print(
        f"{'MEAN':16s} refined {_fmt(m['refined'])}  "
        f"coarse {_fmt(m['coarse'])}  baseline {_fmt(m['baseline'])}"
    )
