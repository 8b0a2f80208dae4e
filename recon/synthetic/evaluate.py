"""Track and depth errors on synthetic clips, and a report of them
(python -m recon.synthetic.evaluate).

    python -m recon.synthetic.evaluate [--clips 14] [--frames 10] [--long 50] [--out figures.json]

measures, on fresh clips of the default distribution: the median static-track end-point error of
``compute_tracks`` over 10 frames (all camera motions), the depth abs-rel of ``estimate_depth`` on
static pixels (translating cameras), CPU times, and optionally tracks + depth on a long clip.
Metric definitions are in recon.evaluate.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from common.atomic import atomic_write_json
from recon.evaluate import depth_abs_rel, query_points, track_metrics
from recon.synthetic.clip import SyntheticClip, make_clip
from recon.types import Depth, Tracks


def synthetic_track_errors(clip: SyntheticClip, tracks: Tracks) -> dict[str, float]:
    """track_metrics of predicted tracks on a SyntheticClip, over its static points.

    The ground truth is the clip's exact track of each predicted track's first visible position.
    """
    gt, dynamic = clip.gt_tracks(query_points(tracks))
    return track_metrics(tracks, gt, ~dynamic)


def synthetic_depth_errors(clip: SyntheticClip, depth: Depth) -> dict[str, float]:
    """abs-rel of estimated depth on a SyntheticClip's static pixels: all of them (holes filled
    or not) and the confident ones, with the fraction of static pixels that are confident."""
    static = ~clip.video.gt_masks
    confident = static & (depth.confidence > 0)
    return {
        "abs_rel": depth_abs_rel(depth.depth, clip.depth, static),
        "abs_rel_confident": depth_abs_rel(depth.depth, clip.depth, confident),
        "confident_fraction": float(confident.sum() / max(static.sum(), 1)),
    }


def _synthetic_figures(args: argparse.Namespace) -> dict[str, Any]:
    """Track EPE, depth abs-rel and CPU times on synthetic clips."""
    from recon.depth import DepthConfig, estimate_depth
    from recon.tracks import TrackConfig, compute_tracks

    motions = ["sideways", "orbit", "forward", "follow", "pan", "handheld", "static"]
    translating = ["sideways", "orbit", "forward", "follow"]
    out: dict[str, Any] = {"clips": []}
    for k in range(args.clips):
        seed = args.seed + k
        for kind, motion_list in (("tracks", motions), ("depth", translating)):
            motion = motion_list[k % len(motion_list)]
            t = time.process_time()
            clip = make_clip(seed, camera_motion=motion, num_frames=args.frames)
            row: dict[str, Any] = {
                "seed": seed,
                "test": kind,
                "motion": motion,
                "make_clip_cpu_s": time.process_time() - t,
            }
            t = time.process_time()
            if kind == "tracks":
                tracks = compute_tracks(clip.video.frames, TrackConfig(grid=tuple(args.grid)))
                row["cpu_s"] = time.process_time() - t
                row.update(synthetic_track_errors(clip, tracks))
            else:
                depth = estimate_depth(clip.video.frames, clip.cameras, DepthConfig())
                row["cpu_s"] = time.process_time() - t
                row.update(synthetic_depth_errors(clip, depth))
            out["clips"].append(row)
            print(json.dumps(row), flush=True)
    tr = [r for r in out["clips"] if r["test"] == "tracks"]
    de = [r for r in out["clips"] if r["test"] == "depth"]
    out["summary"] = {
        "track_epe_median_of_clips": float(np.nanmedian([r["epe_median"] for r in tr])),
        "track_epe_max_of_clips": float(np.nanmax([r["epe_median"] for r in tr])),
        "track_coverage_mean": float(np.mean([r["coverage"] for r in tr])),
        "depth_abs_rel_median_of_clips": float(np.nanmedian([r["abs_rel"] for r in de])),
        "depth_abs_rel_mean_of_clips": float(np.nanmean([r["abs_rel"] for r in de])),
        "depth_abs_rel_confident_median_of_clips": float(
            np.nanmedian([r["abs_rel_confident"] for r in de])
        ),
        "depth_clips_within_10pct": float(np.mean([r["abs_rel"] <= 0.10 for r in de])),
        "make_clip_cpu_s_median": float(np.median([r["make_clip_cpu_s"] for r in out["clips"]])),
    }
    if args.long:
        clip = make_clip(args.seed, camera_motion="sideways", num_frames=args.long)
        flows: dict = {}
        t = time.process_time()
        compute_tracks(clip.video.frames, flows=flows)
        t_tracks = time.process_time() - t
        t = time.process_time()
        estimate_depth(clip.video.frames, clip.cameras, flows=flows)
        out["summary"].update(
            {
                f"tracks_cpu_s_{args.long}_frames": t_tracks,
                f"depth_cpu_s_{args.long}_frames": time.process_time() - t,
            }
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Geometry errors on synthetic clips (track EPE, depth abs-rel, CPU time)."
    )
    parser.add_argument("--clips", type=int, default=14, help="clips per test")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--grid", type=int, nargs=2, default=(60, 34), help="query grid for the EPE test"
    )
    parser.add_argument(
        "--long",
        type=int,
        default=50,
        help="also time tracks + depth on a clip this long (0 = skip)",
    )
    parser.add_argument("--out", type=str, default="", help="write the figures as JSON here")
    args = parser.parse_args()
    figures = _synthetic_figures(args)
    print(json.dumps(figures["summary"], indent=2))
    if args.out:
        atomic_write_json(args.out, figures)


if __name__ == "__main__":
    main()
