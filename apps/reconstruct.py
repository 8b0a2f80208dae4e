"""Reconstruct the static scene of a video with moving objects: masks, cameras, static 3DGS.

    python apps/reconstruct.py SCENE [--out OUT] [--config configs/NAME.yaml]
                               [--masks pred|gt|none] [--set KEY=VALUE ...]
    python apps/reconstruct.py --demo [--out OUT]

SCENE is a folder of frames (*.jpg, *.png, *.tif, *.webp, *.bmp; sorted by name), a folder with
images/ and optional masks/, a DAVIS-style root with --set scene.sequence=NAME (or its
JPEGImages/480p/NAME folder), or a video file. --masks: pred = predicted dynamic masks (default),
gt = the scene's ground-truth masks, none = plain 3DGS. Stages are resumable: rerunning the same
command reuses finished stages (--force recomputes everything). The outputs are described in
README.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import _bootstrap  # noqa: F401

from common.atomic import describe_os_error
from common.config import ConfigError, add_config_arguments, load_config

ROOT = Path(__file__).resolve().parents[1]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("scene", nargs="?", help="input scene (see above)")
    p.add_argument(
        "--demo",
        action="store_true",
        help="generate a built-in synthetic dynamic scene and run on it",
    )
    p.add_argument(
        "--out",
        type=Path,
        help=(
            "output folder (default out/<scene name>; "
            "out/<sequence> for a DAVIS root, out/demo for --demo)"
        ),
    )
    p.add_argument(
        "--masks",
        choices=["pred", "gt", "none"],
        help="which dynamic masks to exclude (default pred)",
    )
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument(
        "--seed", type=int, help="seed (default from the config; also the demo scene's seed)"
    )
    add_config_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.demo == bool(args.scene):
        print("error: give a SCENE or --demo (not both)", file=sys.stderr)
        return 2
    from stillsplat.pipeline import PipelineConfig, PipelineError, run_pipeline

    preset = args.config or str(ROOT / "configs" / ("demo.yaml" if args.demo else "default.yaml"))
    overrides = list(args.overrides)
    if args.masks:
        overrides.append(f"masks={args.masks}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.demo:
        from stillsplat.demo import DemoPipelineConfig as config_class
    else:
        config_class = PipelineConfig
    try:
        cfg = load_config(config_class, preset, overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        if args.demo:
            from stillsplat.demo import run_demo

            metrics = run_demo(
                args.out or Path("out/demo"), cfg, force=args.force, quiet=args.quiet
            )
        else:
            scene = Path(args.scene)
            # a DAVIS-style root holds many sequences: each gets its own default folder
            name = cfg.scene.sequence or (scene.stem if scene.is_file() else scene.resolve().name)
            out = args.out or Path("out") / name
            metrics = run_pipeline(scene, out, cfg, force=args.force, quiet=args.quiet)
    except (PipelineError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # a file that went missing, permissions, a full disk
        print(f"error: {describe_os_error(e)}", file=sys.stderr)
        return 1
    if not args.quiet:
        keys = (
            "static_psnr_vs_truth",
            "static_ssim_vs_truth",
            "static_psnr_vs_truth_seen",
            "psnr_static_vs_input",
            "ssim_static_vs_input",
            "gaussians",
            "total_wall_s",
            "peak_rss_mb",
        )
        summary = ", ".join(f"{k}={metrics[k]}" for k in keys if k in metrics)
        print(f"done: {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
