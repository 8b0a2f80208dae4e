"""Rasterizer speed and memory:
``python apps/benchmark.py raster --out DIR [--configs 50k@427x240,...]``.

Each configuration runs in a fresh subprocess (so its peak RSS is its own), renders the benchmark
scene (``splatting.rasterizer.bench_scene``) and times forward and forward+backward (L1 loss against
a random target, gradients to every Gaussian parameter): medians over ``--repeats`` runs after a
warm-up, CPU seconds = process time of all threads. The same run times the dense reference
rasterizer on a small scene and reports the speed ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from common.atomic import atomic_write_json, atomic_write_text

DEFAULT_CONFIGS = "20k@427x240,50k@427x240,100k@427x240,50k@854x480"
REFERENCE_CONFIG = "1k@107x60"
TARGET = {"n": 50000, "width": 427, "height": 240, "fwdbwd_cpu_s": 2.0, "peak_rss_mb": 1500}


def parse_config(text: str) -> tuple[int, int, int]:
    """``"50k@427x240"`` -> (50000, 427, 240)."""
    try:
        count, size = text.strip().lower().split("@")
        mult = 1000 if count.endswith("k") else 1
        n = int(float(count.rstrip("k")) * mult)
        w, h = (int(v) for v in size.split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"bad config {text!r}: expected like 50k@427x240") from e
    if n < 0 or w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"bad config {text!r}: sizes must be positive")
    return n, w, h


def _timed(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm-up
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return statistics.median(cpu), statistics.median(wall)


def run_one(n: int, width: int, height: int, repeats: int, renderer: str = "fast") -> dict:
    """Time one configuration in this process."""
    from splatting.rasterizer import bench_scene, count_pairs, rasterize
    from splatting.reference import rasterize_dense

    scene = bench_scene(n, width, height)
    target = torch.rand(height, width, 3, generator=torch.Generator().manual_seed(1))
    names = ("means", "quats", "scales", "opacities", "colors", "staticness")

    def render(grad: bool):
        inputs = {
            k: (v.clone().requires_grad_(grad) if k in names else v) for k, v in scene.items()
        }
        if renderer == "fast":
            color = rasterize(**inputs).color
        else:
            color = rasterize_dense(**inputs)["color"]
        if grad:
            (color - target).abs().mean().backward()

    fwd_cpu, fwd_wall = _timed(lambda: render(False), repeats)
    fb_cpu, fb_wall = _timed(lambda: render(True), repeats)
    return {
        "n": n,
        "width": width,
        "height": height,
        "renderer": renderer,
        "fwd_cpu_s": round(fwd_cpu, 4),
        "fwdbwd_cpu_s": round(fb_cpu, 4),
        "fwd_wall_s": round(fwd_wall, 4),
        "fwdbwd_wall_s": round(fb_wall, 4),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "pairs": count_pairs(**scene),
        "threads": torch.get_num_threads(),
    }


def _subprocess(config: str, repeats: int, threads: int, renderer: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    root = Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [
        sys.executable,
        "-m",
        "splatting.benchmark",
        "--worker",
        config,
        "--repeats",
        str(repeats),
    ]
    cmd += ["--threads", str(threads), "--renderer", renderer]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"benchmark worker for {config} failed:\n{res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", required=True, type=Path, help="output folder for results.json and report.md"
    )
    p.add_argument(
        "--configs",
        default=DEFAULT_CONFIGS,
        help=f"comma-separated N@WxH (default {DEFAULT_CONFIGS})",
    )
    p.add_argument(
        "--repeats", type=int, default=5, help="timed runs per measurement (median), >= 3"
    )
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument(
        "--reference",
        default=REFERENCE_CONFIG,
        help="small config also timed with the dense reference",
    )


def run(args: argparse.Namespace) -> None:
    if args.repeats < 3:
        raise SystemExit("--repeats must be at least 3 (results are medians)")
    configs = [c for c in args.configs.split(",") if c.strip()]
    for c in configs + [args.reference]:
        parse_config(c)
    results = []
    for c in configs:
        r = _subprocess(c, args.repeats, args.threads, "fast")
        print(
            f"{c:>14}: fwd {r['fwd_cpu_s']:.3f} CPU-s, "
            f"fwd+bwd {r['fwdbwd_cpu_s']:.3f} CPU-s ({r['fwdbwd_wall_s']:.3f} s wall), "
            f"peak RSS {r['peak_rss_mb']:.0f} MB, {r['pairs']:,} pairs",
            flush=True,
        )
        results.append(r)
    fast_ref = _subprocess(args.reference, args.repeats, args.threads, "fast")
    dense_ref = _subprocess(args.reference, args.repeats, args.threads, "dense")
    ratio = dense_ref["fwdbwd_cpu_s"] / max(fast_ref["fwdbwd_cpu_s"], 1e-9)
    print(
        f"dense reference at {args.reference}: fwd+bwd {dense_ref['fwdbwd_cpu_s']:.3f} CPU-s vs "
        f"{fast_ref['fwdbwd_cpu_s']:.3f} CPU-s -> {ratio:.1f}x faster"
    )
    out = {
        "configs": results,
        "reference": {
            "config": args.reference,
            "dense": dense_ref,
            "fast": fast_ref,
            "fwdbwd_ratio": round(ratio, 2),
        },
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
        },
        "target": TARGET,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "results.json", out)
    atomic_write_text(args.out / "report.md", report(out))
    print(f"wrote {args.out / 'results.json'} and {args.out / 'report.md'}")


def report(res: dict) -> str:
    lines = [
        "# Rasterizer benchmark",
        "",
        f"torch {res['machine']['torch']}, {res['machine']['platform']}; medians after a warm-up; "
        "CPU-s = process time of all threads.",
        "",
        "| N | image | fwd CPU-s | fwd+bwd CPU-s | fwd wall s | "
        "fwd+bwd wall s | peak RSS MB | pairs | threads |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["configs"]:
        lines.append(
            f"| {r['n']:,} | {r['width']}x{r['height']} | {r['fwd_cpu_s']:.3f} | "
            f"{r['fwdbwd_cpu_s']:.3f} | {r['fwd_wall_s']:.3f} | {r['fwdbwd_wall_s']:.3f} | "
            f"{r['peak_rss_mb']:.0f} | {r['pairs']:,} | {r['threads']} |"
        )
    ref = res["reference"]
    t = res["target"]
    lines += [
        "",
        f"Dense reference (every pixel x every Gaussian) at {ref['config']}: "
        f"fwd+bwd {ref['dense']['fwdbwd_cpu_s']:.3f} CPU-s vs "
        f"{ref['fast']['fwdbwd_cpu_s']:.3f} CPU-s for the tiled rasterizer "
        f"({ref['fwdbwd_ratio']:.1f}x).",
        "",
        f"Target: <= {t['fwdbwd_cpu_s']} CPU-s fwd+bwd and <= {t['peak_rss_mb']} MB peak RSS at "
        f"{t['n']:,} Gaussians, {t['width']}x{t['height']}.",
    ]
    return "\n".join(lines) + "\n"


def _worker_main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--worker", required=True)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--renderer", choices=["fast", "dense"], default="fast")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    n, w, h = parse_config(a.worker)
    print(json.dumps(run_one(n, w, h, a.repeats, a.renderer)))


if __name__ == "__main__":
    _worker_main()
