"""Train the mask head (segmentation.head) and measure it leave-one-video-out.

    python apps/train_mask_head.py [--davis-root ROOT] [--sequences a,b] [--geometry DIR]
                                   [--leave-one-out DIR] [--config FILE] [--set KEY=VALUE ...]

Trains on generated clips and, with ``--davis-root``, on the first ``max_frames`` frames of the
DAVIS-layout videos there (their ground-truth masks), and writes the weights to ``out`` (default
segmentation/weights/mask_head.pt) with the resolved configuration (``<out stem>.yaml``) and the
training record (``<out stem>.json``). Inputs are computed by the pipeline's own stages and cached
under ``cache``; ``--geometry`` shares the mask benchmark's geometry cache (``DIR/geometry``).

``--leave-one-out DIR`` first scores every video with a head trained without it (and with one
trained on the generated clips alone), next to the masks without a head, and writes
``DIR/results.json`` and ``DIR/report.md``: the figures to quote for videos the head has seen.
Each video's head is kept as ``DIR/folds/NAME.pt`` (``segmentation.head.weights`` for other
benchmarks of that video).
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "2")

import time
from pathlib import Path

import _bootstrap  # noqa: F401
import torch

from common.atomic import atomic_write_json, atomic_write_text
from common.config import add_config_arguments, load_config, save_config, to_dict
from segmentation.benchmark import davis_sequences
from segmentation.head import save_head
from segmentation.head_training import (
    HeadTrainConfig,
    leave_one_out,
    synthetic_samples,
    train_head,
    video_samples,
)
from segmentation.metrics import METRICS


def write_report(path: Path, results: dict) -> None:
    variants = list(results["mean"])
    head = " | ".join(f"{v} IoU" for v in variants)
    lines = [
        "# Mask head, leave one video out",
        "",
        "Per video: `loo` = the head trained on the generated clips and the other videos, "
        "`synthetic` = trained on the generated clips only, `refined` = Algorithm 1 on the coarse "
        "masks (no head), `coarse` = track probabilities above α; `+refine` = Algorithm 1 on the "
        "head's mask. Percent, per frame at the ground-truth resolution.",
        "",
        f"| sequence | {head} |",
        "|---|" + "---|" * len(variants),
    ]
    for name, r in results["sequences"].items():
        lines.append(f"| {name} | " + " | ".join(f"{r[v]['iou']:.1f}" for v in variants) + " |")
    lines += ["", "| mean | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]
    for v, m in results["mean"].items():
        lines.append(f"| {v} | " + " | ".join(f"{m[k]:.1f}" for k in METRICS) + " |")
    atomic_write_text(path, "\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--davis-root",
        default=os.environ.get("DAVIS_ROOT"),
        help="DAVIS root with ground-truth masks (default $DAVIS_ROOT; none: generated clips)",
    )
    parser.add_argument("--sequences", default="", help="comma-separated names (default: all)")
    parser.add_argument("--geometry", default=None, help="geometry cache folder (per video)")
    parser.add_argument(
        "--leave-one-out", default=None, metavar="DIR", help="score leave-one-video-out into DIR"
    )
    parser.add_argument(
        "--no-train", action="store_true", help="with --leave-one-out: write no weights"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_config_arguments(parser)
    args = parser.parse_args()
    cfg = load_config(HeadTrainConfig, args.config, args.overrides)
    progress = not args.quiet
    torch.set_num_threads(cfg.threads)
    wall0 = time.time()
    synthetic = synthetic_samples(cfg, progress=progress)
    videos = {}
    if args.davis_root:
        root = Path(args.davis_root)
        names = davis_sequences(root, args.sequences)
        videos = video_samples(root, names, cfg, geometry=args.geometry, progress=progress)
    if args.leave_one_out:
        if len(videos) < 2:
            raise SystemExit("--leave-one-out needs --davis-root with at least two videos")
        out = Path(args.leave_one_out)
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.yaml")
        results = leave_one_out(cfg, synthetic, videos, folds=out / "folds", progress=progress)
        atomic_write_json(out / "results.json", results)
        write_report(out / "report.md", results)
        print((out / "report.md").read_text())
        if args.no_train:
            return
    head, record = train_head(cfg, synthetic, list(videos.values()), progress=progress)
    record["wall_s"] = time.time() - wall0
    record["trained_on"] = "generated clips" + (
        f" and {len(videos)} videos with ground-truth masks" if videos else ""
    )
    out_path = Path(cfg.out)
    save_head(out_path, head, record)
    save_config(cfg, out_path.with_suffix(".yaml"))
    atomic_write_json(out_path.with_suffix(".json"), {**record, "config": to_dict(cfg)})
    print(f"wrote {out_path} ({record['cpu_s']:.0f} CPU-s of training)")


if __name__ == "__main__":
    main()
