"""``python apps/benchmark.py cameras --davis-root ROOT [--sequences a,b] --out DIR``

For every DAVIS sequence: which camera path was taken, how many frames registered, points,
reprojection error, f/W and CPU seconds (no masks unless ``--masks gt``). On synthetic clips with
ground truth: rotation and focal-length error of the cameras (with and without GT masks), track
end-point error, and depth abs-rel (from the ground-truth cameras and from the estimated ones). Plus
the CPU time of the whole geometry stage (tracks + cameras + depth) on one 50-frame 427x240 clip.
Writes ``DIR/results.json`` and ``DIR/report.md``; results are rewritten after every sequence, so an
interrupted run keeps what it finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic import atomic_write_json, atomic_write_text

# camera motions of the synthetic clips (recon.synthetic.world.CAMERA_MOTIONS)
SYNTHETIC_MOTIONS = ("static", "pan", "forward", "sideways", "orbit", "handheld", "follow")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--davis-root",
        default=os.environ.get("DAVIS_ROOT"),
        help="DAVIS root (default: $DAVIS_ROOT)",
    )
    p.add_argument("--sequences", default="", help="comma-separated sequence names (default: all)")
    p.add_argument("--out", required=True, help="output folder for results.json and report.md")
    p.add_argument(
        "--max-frames", type=int, default=50, help="frames per sequence (0 = all; default 50)"
    )
    p.add_argument("--width", type=int, default=427, help="working width in pixels (default 427)")
    p.add_argument(
        "--masks",
        choices=("none", "gt"),
        default="none",
        help="pass GT masks to feature extraction",
    )
    p.add_argument(
        "--synthetic", type=int, default=3, help="synthetic clips per camera motion (0 = skip)"
    )
    p.add_argument(
        "--motions",
        default=",".join(SYNTHETIC_MOTIONS),
        help=f"camera motions of the synthetic clips (default: {','.join(SYNTHETIC_MOTIONS)})",
    )
    p.add_argument("--synthetic-frames", type=int, default=16, help="frames per synthetic clip")
    p.add_argument(
        "--timing-frames",
        type=int,
        default=50,
        help="frames of the geometry timing clip (0 = skip)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="COLMAP threads (default 1; CPU seconds are reported)",
    )
    p.add_argument(
        "--paths",
        default="",
        help="camera paths tried in order, e.g. incremental,fixed_focal,global,rotation_only to "
        "leave out the tracks path (default: all, as the pipeline)",
    )
    p.add_argument("--workdir", default=None, help="keep COLMAP databases and models here")
    p.add_argument(
        "--save-cameras",
        default=None,
        help=(
            "write DIR/<sequence>/cameras.json and tracks.npz "
            "(reusable as the masks benchmark's --geometry folder)"
        ),
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def camera_config(args: argparse.Namespace):
    """The cameras stage's defaults with the benchmark's threads and paths."""
    from recon.sfm import CameraConfig

    cfg = CameraConfig(num_threads=args.threads)
    paths = tuple(p for p in getattr(args, "paths", "").split(",") if p)
    return dataclasses.replace(cfg, paths=paths) if paths else cfg


def _round(x: Any) -> Any:
    if isinstance(x, float):
        return round(x, 4) if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_round(v) for v in x]
    return x


def run_camera_sequence(root: str, name: str, args: argparse.Namespace) -> dict[str, Any]:
    """Cameras for one DAVIS sequence; the summary row of results.json."""
    from recon.scene_io import load_scene
    from recon.sfm import estimate_cameras
    from recon.tracks import compute_tracks

    scene = load_scene(root, sequence=name, max_frames=args.max_frames, width=args.width)
    video = scene.video
    masks = video.gt_masks if args.masks == "gt" else None
    workdir = Path(args.workdir) / name if args.workdir else None
    t0 = time.process_time()
    tracks = compute_tracks(video.frames)  # as the pipeline gives them to the cameras stage
    tracks_cpu = time.process_time() - t0
    t0 = time.process_time()
    cams, pts = estimate_cameras(
        video, camera_config(args), masks=masks, workdir=workdir, tracks=tracks
    )
    cpu = time.process_time() - t0
    if args.save_cameras:
        from common.atomic import atomic_save_npz

        folder = Path(args.save_cameras) / name
        folder.mkdir(parents=True, exist_ok=True)
        cams.save(folder / "cameras.json")
        atomic_save_npz(folder / "tracks.npz", xy=tracks.xy, visible=tracks.visible)
    info = cams.info
    poses_finite = bool(np.isfinite(cams.T_cam_world).all() and np.isfinite(cams.K).all())
    return {
        "path": info["path"],
        "registered": int(info.get("registered", 0)),
        "frames": len(video),
        "points": int(len(pts)),
        "reproj_px": float(info.get("reproj_px", float("nan"))),
        "f_over_w": float(cams.K[0, 0, 0] / cams.width),
        "cpu_s": cpu,
        "tracks_cpu_s": tracks_cpu,
        "track_support": _track_support(cams, pts, tracks),
        "every_frame_posed": poses_finite and len(cams) == len(video),
        "interpolated": len(info.get("interpolated", [])),
        "static_frac": info.get("static_frac"),
        "reliable": info.get("reliable", True),
        "reason": info.get("reason", ""),
        "attempts": [
            {
                k: a.get(k)
                for k in (
                    "path",
                    "seed",
                    "registered",
                    "points",
                    "reproj_px",
                    "f_over_w",
                    "static_frac",
                    "passed",
                    "reasons",
                    "cpu_s",
                )
            }
            for a in info.get("attempts", [])
        ],
    }


def _track_support(cams, pts, tracks) -> dict[str, Any]:
    """recon.pose_checks.track_support of the cameras, and its gap (fundamental - cameras)."""
    from recon.pose_checks import track_support_of

    sup = track_support_of(tracks.xy, tracks.visible, cams.K, cams.T_cam_world, pts.xyz)
    cam, fund = sup["cameras"], sup["fundamental"]
    gap = None if cam is None or fund is None else fund - cam
    return {"cameras": cam, "fundamental": fund, "gap": gap}


def run_synthetic(args: argparse.Namespace) -> dict[str, Any]:
    """Camera, track and depth errors on synthetic clips with ground truth."""
    from recon.depth import estimate_depth
    from recon.evaluate import camera_errors
    from recon.sfm import SFM_PATHS, estimate_cameras
    from recon.synthetic import make_clip
    from recon.synthetic.evaluate import synthetic_depth_errors, synthetic_track_errors
    from recon.track_ba import refine_with_tracks
    from recon.tracks import compute_tracks

    rows = []
    motions = [m for m in args.motions.split(",") if m]
    for motion in motions:
        for seed in range(args.synthetic):
            clip = make_clip(seed, camera_motion=motion, num_frames=args.synthetic_frames)
            row: dict[str, Any] = {
                "seed": seed,
                "motion": motion,
                "dynamic_frac": float(clip.video.gt_masks.mean()),
            }
            cams = None
            flows: dict = {}
            tracks = compute_tracks(clip.video.frames, flows=flows)
            for label, masks in (("none", None), ("gt", clip.video.gt_masks)):
                t0 = time.process_time()
                cfg = dataclasses.replace(camera_config(args), min_points=300)
                # the tracks for the track paths; the refinement on them is measured below
                cams, _ = estimate_cameras(
                    clip.video,
                    dataclasses.replace(
                        cfg, track_ba=dataclasses.replace(cfg.track_ba, enabled=False)
                    ),
                    masks=masks,
                    tracks=tracks,
                )
                err = camera_errors(cams, clip.cameras)
                row[f"masks_{label}"] = {
                    "path": cams.info["path"],
                    **err,
                    "cpu_s": time.process_time() - t0,
                }
                # the same cameras refined on the dense tracks (what the pipeline uses)
                if cams.info["path"] in SFM_PATHS:
                    t0 = time.process_time()
                    refined, _, ba = refine_with_tracks(
                        cams, tracks, clip.video.frames, masks, cfg.track_ba
                    )
                    row[f"masks_{label}_track_ba"] = {
                        "accepted": ba["accepted"],
                        **camera_errors(refined, clip.cameras),
                        "cpu_s": time.process_time() - t0,
                    }
            row["tracks"] = synthetic_track_errors(clip, tracks)
            row["track_epe_px"] = row["tracks"]["epe_median"]
            # depth from the ground-truth cameras (the depth stage's own accuracy) ...
            depth = estimate_depth(clip.video.frames, clip.cameras, flows=flows)
            row["depth"] = synthetic_depth_errors(clip, depth)
            row["depth_abs_rel"] = row["depth"]["abs_rel"]
            # ... and from the estimated cameras (the geometry stage end to end, GT masks)
            depth_est = estimate_depth(
                clip.video.frames, cams, flows=flows, masks=clip.video.gt_masks
            )
            row["depth_abs_rel_est_cameras"] = synthetic_depth_errors(clip, depth_est)["abs_rel"]
            rows.append(row)
    return {"clips": rows, "summary": synthetic_summary(rows)}


def _num(x: Any) -> float:
    """A figure of results.json as a float (NaN is written as null)."""
    return float("nan") if x is None else float(x)


def synthetic_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over the synthetic clips; adds each row's ``final_<masks>`` cameras (what the
    pipeline uses: the refinement on the tracks where it was accepted)."""
    summary: dict[str, Any] = {}
    for label in ("none", "gt"):
        for r in rows:  # what the pipeline uses: the refinement on the tracks where accepted
            ba = r.get(f"masks_{label}_track_ba")
            r[f"final_{label}"] = (
                {"path": r[f"masks_{label}"]["path"] + " + track_ba", **ba}
                if ba is not None and ba["accepted"]
                else r[f"masks_{label}"]
            )
        for run in (f"masks_{label}", f"final_{label}"):
            rot = [r[run]["rot_err_deg_median"] for r in rows]
            foc = [r[run]["focal_err_rel"] for r in rows]
            tdir = [_num(r[run]["tdir_err_deg_median"]) for r in rows]
            tdir = [t for t in tdir if np.isfinite(t)]
            summary[run] = {
                "rot_err_deg_median": float(np.median(rot)) if rot else None,
                "focal_err_rel_median": float(np.median(foc)) if foc else None,
                "tdir_err_deg_median": float(np.median(tdir)) if tdir else None,
                "clips_rot_le_1deg": int(sum(r <= 1.0 for r in rot)),
                "clips_focal_le_5pct": int(sum(f <= 0.05 for f in foc)),
                "clips": len(rows),
            }
        # the structure-from-motion clips, before and after the refinement on the tracks
        runs = (f"masks_{label}", f"masks_{label}_track_ba")
        sfm = [r for r in rows if runs[1] in r]
        summary[runs[1]] = {
            "clips": len(sfm),
            "accepted": int(sum(r[runs[1]]["accepted"] for r in sfm)),
            **{
                key: [
                    float(np.nanmedian([_num(r[run][key]) for r in sfm])) if sfm else None
                    for run in runs
                ]
                for key in ("rot_err_deg_median", "tdir_err_deg_median")
            },
        }
    for key in ("track_epe_px", "depth_abs_rel", "depth_abs_rel_est_cameras"):
        vals = [r[key] for r in rows if r.get(key) is not None and np.isfinite(r[key])]
        summary[f"{key}_median"] = float(np.median(vals)) if vals else None
    return summary


def run_timing(args: argparse.Namespace) -> dict[str, Any]:
    """CPU seconds of tracks + cameras + depth for one synthetic clip of ``timing_frames`` at
    427x240."""
    from recon.depth import estimate_depth
    from recon.sfm import CameraConfig, estimate_cameras
    from recon.synthetic import make_clip
    from recon.tracks import compute_tracks

    clip = make_clip(
        0, camera_motion="sideways", num_frames=args.timing_frames, width=427, height=240
    )
    out: dict[str, Any] = {
        "frames": args.timing_frames,
        "size": "427x240",
        "clip": "synthetic seed 0, sideways",
    }
    flows: dict = {}
    t0 = time.process_time()
    tracks = compute_tracks(clip.video.frames, flows=flows)
    out["tracks_cpu_s"] = time.process_time() - t0
    t0 = time.process_time()
    cams, _ = estimate_cameras(clip.video, CameraConfig(num_threads=args.threads), tracks=tracks)
    out["cameras_cpu_s"] = time.process_time() - t0
    out["cameras_path"] = cams.info["path"]
    t0 = time.process_time()
    estimate_depth(clip.video.frames, cams, flows=flows)
    out["depth_cpu_s"] = time.process_time() - t0
    out["total_cpu_s"] = out["tracks_cpu_s"] + out["cameras_cpu_s"] + out["depth_cpu_s"]
    return out


def write_camera_report(results: dict[str, Any], out: Path) -> None:
    lines = ["# Camera benchmark", ""]
    s = results.get("settings", {})
    lines.append(
        f"DAVIS root `{s.get('davis_root')}`, {s.get('max_frames')} frames per sequence at width "
        f"{s.get('width')}, masks: {s.get('masks')}. CPU seconds are process time."
    )
    lines += [
        "",
        "| sequence | path | registered | frames | points | "
        "reproj px | f/W | static frac | track support gap | CPU s | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.get("sequences", {}).items():
        if "error" in r:
            lines.append(f"| {name} | ERROR | | | | | | | | | {r['error'][:80]} |")
            continue
        sf = r.get("static_frac")
        gap = (r.get("track_support") or {}).get("gap")
        note = r.get("reason", "")
        if r.get("interpolated"):
            note += f"; {r['interpolated']} pose(s) interpolated"
        if not r.get("reliable", True):
            note += "; UNRELIABLE"
        lines.append(
            f"| {name} | {r['path']} | {r['registered']} | {r['frames']} | "
            f"{r['points']} | {r['reproj_px']:.3f} | {r['f_over_w']:.3f} | "
            f"{'' if sf is None else f'{sf:.2f}'} | {_fmt(gap)} | "
            f"{r['cpu_s']:.1f} | {note} |"
        )
    seqs = [r for r in results.get("sequences", {}).values() if "error" not in r]
    if seqs:
        gaps = [r["track_support"]["gap"] for r in seqs if r.get("track_support", {}).get("gap")]
        lines += [
            "",
            f"Every frame posed: {sum(r['every_frame_posed'] for r in seqs)}/{len(seqs)} "
            f"sequences; median track support gap {_fmt(float(np.median(gaps)) if gaps else None)}"
            f"; median cameras CPU s {float(np.median([r['cpu_s'] for r in seqs])):.1f}.",
        ]
    syn = results.get("synthetic")
    if syn:
        lines += ["", "## Synthetic clips (ground truth)", ""]
        lines += [
            "The cameras the pipeline uses (the refinement on the tracks where it is accepted). "
            "Rotation error: median over the frames of the angle of R_i R_0^T against the truth; "
            "translation direction: the same for the camera centres seen from frame 0.",
            "",
            "| motion | seed | dyn frac | path (no masks) | rot ° | t dir ° | focal err | "
            "path (GT masks) | rot ° | t dir ° | focal err | track EPE px | "
            "depth abs-rel (GT cams) | depth abs-rel (est. cams) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in syn["clips"]:
            a, b = r["final_none"], r["final_gt"]
            lines.append(
                f"| {r['motion']} | {r['seed']} | {r['dynamic_frac']:.2f} | "
                f"{a['path']} | {a['rot_err_deg_median']:.2f} | {_fmt(a['tdir_err_deg_median'])} | "
                f"{a['focal_err_rel']:.3f} | {b['path']} | {b['rot_err_deg_median']:.2f} | "
                f"{_fmt(b['tdir_err_deg_median'])} | {b['focal_err_rel']:.3f} | "
                f"{_fmt(r.get('track_epe_px'))} | {_fmt(r.get('depth_abs_rel'))} | "
                f"{_fmt(r.get('depth_abs_rel_est_cameras'))} |"
            )
        lines += ["", "| cameras | rot ° (median) | clips ≤ 1° | t dir ° | focal err | clips |"]
        lines += ["|---|---|---|---|---|---|"]
        for run, summ in syn["summary"].items():
            if not isinstance(summ, dict) or "clips_rot_le_1deg" not in summ:
                continue
            lines.append(
                f"| {run} | {_fmt(summ['rot_err_deg_median'])} | {summ['clips_rot_le_1deg']} | "
                f"{_fmt(summ['tdir_err_deg_median'])} | {_fmt(summ['focal_err_rel_median'])} | "
                f"{summ['clips']} |"
            )
    t = results.get("timing")
    if t:
        lines += ["", "## Geometry CPU time", "", f"`{t}`"]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")


def _fmt(x: Any) -> str:
    return f"{x:.3f}" if isinstance(x, float) and np.isfinite(x) else ("" if x is None else str(x))


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {
        "settings": {
            "davis_root": args.davis_root,
            "max_frames": args.max_frames,
            "width": args.width,
            "masks": args.masks,
            "threads": args.threads,
            "paths": list(camera_config(args).paths),
        },
        "sequences": {},
    }

    def save() -> None:
        atomic_write_json(out / "results.json", _round(results))
        write_camera_report(results, out)

    if args.davis_root:
        seq_dir = Path(args.davis_root) / "JPEGImages" / "480p"
        if not seq_dir.is_dir():
            raise SystemExit(
                f"{seq_dir} does not exist: --davis-root must hold JPEGImages/480p/<sequence>"
            )
        names = [s for s in args.sequences.split(",") if s] or sorted(
            p.name for p in seq_dir.iterdir() if p.is_dir()
        )
        for name in names:
            if not args.quiet:
                print(f"[cameras] {name} ...", flush=True)
            try:
                results["sequences"][name] = run_camera_sequence(args.davis_root, name, args)
            except Exception as e:  # a crash on one sequence is a result too; keep going
                results["sequences"][name] = {
                    "error": f"{type(e).__name__}: {e}",
                    "traceback": traceback.format_exc(),
                }
            if not args.quiet:
                r = results["sequences"][name]
                print(
                    f"[cameras] {name}: {r.get('path', 'ERROR')} "
                    f"{r.get('registered', '')}/{r.get('frames', '')} cpu {r.get('cpu_s', 0):.0f}s",
                    flush=True,
                )
            save()
    elif not args.quiet:
        print("[cameras] no --davis-root and no $DAVIS_ROOT: DAVIS part skipped")
    if args.synthetic:
        results["synthetic"] = run_synthetic(args)
        save()
    if args.timing_frames:
        results["timing"] = run_timing(args)
    save()
    if not args.quiet:
        print(f"[cameras] wrote {out / 'results.json'} and {out / 'report.md'}")
