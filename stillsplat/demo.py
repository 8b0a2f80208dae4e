"""The built-in example: a synthetic dynamic scene, reconstructed end to end.

The generator knows the true static background of every view, so the demo reports how close the
static-scene renders come to it (``static_psnr_vs_truth``, ``static_ssim_vs_truth``) besides the
mask metrics against the exact dynamic masks and the camera errors against the true cameras
(``cameras_vs_truth``). Part of the background can stay hidden behind a moving object in every
frame (an object that barely moves, or one that moves with the camera); no reconstruction from
the clip can recover it, so ``static_psnr_vs_truth_seen`` leaves it out and
``never_seen_fraction`` says how much of the image it is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from common.atomic import atomic_write_json, read_json
from common.config import to_dict
from recon.evaluate import camera_errors
from recon.synthetic import SyntheticConfig, make_clip, write_clip
from recon.types import Cameras
from splatting.losses import psnr, ssim
from stillsplat.pipeline import (
    PipelineConfig,
    prepare_output_folder,
    read_images,
    resize_stack,
    run_pipeline,
)


@dataclass
class DemoConfig:
    """The generated scene of ``reconstruct.py --demo``."""

    num_frames: int = 24
    camera_motion: str = "orbit"  # a translating camera, so that depth is observable
    num_objects: int = 2
    height: int = 0  # 0 = 240/427 of the working width
    # a typical handheld clip: a phone-like focal length, people-sized objects, a steady camera
    focal_range: tuple[float, float] = (0.9, 1.3)  # focal length / image width
    object_size_range: tuple[float, float] = (0.15, 0.4)  # apparent object height / image height
    camera_speed_range: tuple[float, float] = (2.0, 5.0)  # background motion, pixels per frame
    # object motion, pixels per frame: at 3 px a frame the largest object (40% of 180 px) moves its
    # own size over the 24 frames, so that the background it covers shows in some frame (the
    # generator's full range starts at 0.2 px a frame: an object that hides its background for good)
    object_speed_range: tuple[float, float] = (3.0, 10.0)


@dataclass
class DemoPipelineConfig(PipelineConfig):
    """The pipeline's settings plus the demo scene's (``--set demo.num_frames=48``); only a demo
    run's ``config.yaml`` carries the ``demo`` section."""

    demo: DemoConfig = field(default_factory=DemoConfig)


def run_demo(
    out: str | Path, cfg: DemoPipelineConfig, *, force: bool = False, quiet: bool = False
) -> dict:
    """Generate the demo clip (deterministic in cfg.seed), reconstruct it, add the truth metrics."""
    out = Path(out)
    prepare_output_folder(out)
    d = cfg.demo
    width = cfg.scene.width or 427
    height = d.height or int(round(width * 240 / 427))
    scfg = SyntheticConfig(
        width=width,
        height=height,
        num_frames=d.num_frames,
        camera_motion=d.camera_motion,
        num_objects=d.num_objects,
        focal_range=tuple(d.focal_range),
        object_size_range=tuple(d.object_size_range),
        object_speed_range=tuple(d.object_speed_range),
        camera_speed_range=tuple(d.camera_speed_range),
    )
    clip = make_clip(cfg.seed, scfg)
    scene_dir = out / "input"
    marker = {"seed": cfg.seed, **to_dict(scfg)}
    previous = read_json(scene_dir / "demo.json") if (scene_dir / "demo.json").is_file() else None
    if force or previous != json.loads(json.dumps(marker)):
        write_clip(clip, scene_dir)
        atomic_write_json(scene_dir / "demo.json", marker)
    run_pipeline(scene_dir, out, cfg, force=force, quiet=quiet)
    metrics = read_json(out / "metrics.json")
    metrics.update(static_truth_metrics(out, clip.static_frames, clip.never_seen()))
    # the estimated cameras against the generator's (rotation, focal, translation direction)
    cams = Cameras.load(out / "cameras.json")
    metrics["cameras_vs_truth"] = {
        k: round(float(v), 4) for k, v in camera_errors(cams, clip.cameras).items()
    }
    # per object, the RMS distance (px) of its true tracks from the static point that fits them
    # best: near 0, no geometric cue can tell the object from the static scene
    static_fit = clip.object_static_fit()
    metrics["demo"] = {
        "seed": cfg.seed,
        "motion": clip.info.get("motion", d.camera_motion),
        "frames": d.num_frames,
        "objects": [
            {**{k: o[k] for k in ("kind", "speed_px", "size_frac") if k in o}, "static_fit_px": fit}
            for o, fit in zip(clip.info.get("objects", []), static_fit)
        ],
    }
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def static_truth_metrics(
    out: Path, static_frames: np.ndarray, never_seen: np.ndarray | None = None
) -> dict:
    """PSNR/SSIM of OUT's renders against the true static-only views (known for synthetic scenes).

    never_seen: optional [N, H, W] bool, the background pixels that no frame shows
    (``SyntheticClip.never_seen``). With it, ``static_psnr_vs_truth_seen`` is the PSNR over the
    other pixels (mean over frames), and ``never_seen_fraction`` their share of all pixels: what
    part of the gap to the truth no reconstruction from the clip could close.
    """
    scene = read_json(out / "scene.json")
    n = len(scene["names"])
    renders = read_images(out / "renders", n, ".png")
    H, W = renders.shape[1:3]
    truth = resize_stack(static_frames, W, H, cv2.INTER_AREA)
    r = torch.from_numpy(renders).float() / 255.0
    t = torch.from_numpy(truth).float() / 255.0
    result = {
        "static_psnr_vs_truth": round(float(np.mean([psnr(a, b) for a, b in zip(r, t)])), 3),
        "static_ssim_vs_truth": round(float(np.mean([float(ssim(a, b)) for a, b in zip(r, t)])), 4),
    }
    if never_seen is not None:
        hidden = resize_stack(never_seen.astype(np.uint8), W, H, cv2.INTER_NEAREST) > 0
        seen = torch.from_numpy(~hidden)
        values = [psnr(a, b, m) for a, b, m in zip(r, t, seen) if bool(m.any())]
        result["static_psnr_vs_truth_seen"] = round(float(np.mean(values)), 3)
        result["never_seen_fraction"] = round(float(hidden.mean()), 4)
    return result
