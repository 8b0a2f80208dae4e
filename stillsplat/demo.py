"""The built-in example: a synthetic dynamic scene, reconstructed end to end.

The generator knows the true static background of every view, so the demo reports how close the
static-scene renders come to it (``static_psnr_vs_truth``, ``static_ssim_vs_truth``) besides the
mask metrics against the exact dynamic masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from recon.synthetic import SyntheticConfig, make_clip, write_clip
from stillsplat.io import atomic_write_json, read_json
from stillsplat.pipeline import PipelineConfig, run_pipeline, static_truth_metrics


@dataclass
class DemoScene:
    """The demo clip: a translating camera (so depth is observable) and a few moving objects."""

    num_frames: int = 24
    camera_motion: str = "orbit"
    num_objects: int = 2
    synthetic: dict = field(default_factory=dict)  # further SyntheticConfig fields


def run_demo(out: str | Path, cfg: PipelineConfig, *, force: bool = False, quiet: bool = False, scene: DemoScene | None = None) -> dict:
    out = Path(out)
    scene = scene or DemoScene()
    scfg = SyntheticConfig(
        width=cfg.scene.width or 427,
        height=int(round((cfg.scene.width or 427) * 240 / 427)),
        num_frames=scene.num_frames,
        camera_motion=scene.camera_motion,
        num_objects=scene.num_objects,
        **scene.synthetic,
    )
    clip = make_clip(cfg.seed, scfg)
    scene_dir = out / "input"
    if force or not (scene_dir / "images").is_dir():
        write_clip(clip, scene_dir)
    run_pipeline(scene_dir, out, cfg, force=force, quiet=quiet)
    metrics = read_json(out / "metrics.json")
    metrics.update(static_truth_metrics(out, clip.static_frames))
    metrics["demo"] = {"seed": cfg.seed, "motion": clip.info.get("motion", scene.camera_motion), "frames": scene.num_frames}
    atomic_write_json(out / "metrics.json", metrics)
    return metrics
