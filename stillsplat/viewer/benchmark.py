"""Viewer benchmark: time to first frame and frame rate for synthetic PLYs in headless Chromium.

    python apps/benchmark.py viewer --out DIR [--sizes 200000,12000] [--no-browser]

For each size, a synthetic scene of that many Gaussians is written as a PLY and opened as
``apps/view.py FILE.ply`` would: load (CPU seconds of this process), build the viser scene, then a
headless Chromium with software WebGL connects and the wall-clock time until a page screenshot
shows splats over 2% of the canvas is the time to first frame. Interactivity is the page's
requestAnimationFrame rate over 5 s after moving the view. Browser CPU time (connect, first frame
and the 5 s) is read from /proc (Linux only).
Software WebGL on a CPU is far slower than a browser with a GPU; the numbers bound the latter.
Writes DIR/results.json and DIR/report.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic import atomic_write_json, atomic_write_text
from splatting.gaussians import save_ply
from stillsplat.viewer import browser
from stillsplat.viewer.app import Viewer
from stillsplat.viewer.load import ViewerConfig, load_viewer_scene
from stillsplat.viewer.synthetic import synthetic_scene


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="folder for results.json and report.md")
    parser.add_argument("--sizes", default="200000,12000", help="comma-separated Gaussian counts")
    parser.add_argument(
        "--no-browser", action="store_true", help="measure loading and scene building only"
    )
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for a frame")


def descendants_cpu_s() -> float | None:
    """CPU seconds (user + system, with reaped children) of this process's live descendants."""
    if not os.path.isdir("/proc"):
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    parent, cpu = {}, {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
        parent[int(entry)] = int(fields[1])
        cpu[int(entry)] = sum(int(v) for v in fields[11:15]) / ticks  # utime stime cutime cstime
    found, frontier = set(), {os.getpid()}
    while frontier:
        frontier = {pid for pid, ppid in parent.items() if ppid in frontier and pid not in found}
        found |= frontier
    return float(sum(cpu[pid] for pid in found))


FPS_JS = """(ms) => new Promise((resolve) => {
    let n = 0; const t0 = performance.now();
    const tick = () => { n += 1; if (performance.now() - t0 < ms) requestAnimationFrame(tick);
                         else resolve(1000 * n / (performance.now() - t0)); };
    requestAnimationFrame(tick);
})"""


def measure(ply: Path, timeout_s: float, use_browser: bool) -> dict[str, Any]:
    config = ViewerConfig(port=browser.free_port(), verbose=False)
    w0, c0 = time.monotonic(), time.process_time()
    scene = load_viewer_scene(ply, config)
    row: dict[str, Any] = {"load_cpu_s": time.process_time() - c0, "shown": len(scene.splats)}
    c1 = time.process_time()
    viewer = Viewer(scene, config)
    row["build_cpu_s"] = time.process_time() - c1
    row["ready_wall_s"] = time.monotonic() - w0
    try:
        if use_browser:
            cpu_before = descendants_cpu_s() or 0.0
            with browser.headless_page(
                viewer.url, width=1280, height=720, timeout_s=timeout_s
            ) as page:
                page.add_style_tag(content=browser.HIDE_NOTICES_CSS)
                client = browser.wait_for_client(viewer.server, timeout_s=timeout_s)
                row["connected_wall_s"] = time.monotonic() - w0
                deadline = time.monotonic() + timeout_s
                while (cov := browser.page_coverage(page, timeout_s=timeout_s)[0]) < 0.02:
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"{ply}: no frame with splats within {timeout_s:.0f} s")
                    time.sleep(0.25)
                row["first_frame_wall_s"] = time.monotonic() - w0
                row["first_frame_coverage"] = cov
                client.camera.position = client.camera.position + 0.05 * scene.radius * np.array(
                    [1.0, 0.0, 0.0]
                )
                row["fps_after_move"] = float(page.evaluate(FPS_JS, 5000))
                cpu_after = descendants_cpu_s()
                if cpu_after is not None:
                    row["browser_cpu_s"] = cpu_after - cpu_before
    finally:
        viewer.stop()
    row["server_cpu_s"] = time.process_time() - c0
    return row


def report_md(results: dict[str, Any]) -> str:
    cols = [
        ("gaussians", "Gaussians"),
        ("ply_mb", "PLY MB"),
        ("load_cpu_s", "load CPU s"),
        ("build_cpu_s", "build CPU s"),
        ("first_frame_wall_s", "first frame s (wall)"),
        ("fps_after_move", "frames/s after a move"),
        ("browser_cpu_s", "browser CPU s"),
        ("server_cpu_s", "server CPU s"),
    ]
    lines = [
        "# Viewer: time to first frame",
        "",
        f"Machine: {results['machine']}. Browser: headless Chromium, software WebGL (SwiftShader).",
        "Times from the start of loading; "
        "'first frame' = first page screenshot with splats over 2% of the canvas.",
        "",
        "| " + " | ".join(c[1] for c in cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for row in results["rows"]:
        cells = [
            f"{row[k]:,}" if isinstance(row.get(k), int) else f"{row[k]:.2f}" if k in row else "-"
            for k, _ in cols
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    use_browser = not args.no_browser
    if use_browser and browser.unavailable_reason():
        raise SystemExit(f"error: {browser.unavailable_reason()} (or pass --no-browser)")
    rows = []
    for size in (int(s) for s in args.sizes.split(",") if s.strip()):
        ply = out / f"synthetic_{size}.ply"
        params, _ = synthetic_scene(size)
        save_ply(params, ply)
        row = {
            "gaussians": size,
            "ply_mb": ply.stat().st_size / 1e6,
            **measure(ply, args.timeout, use_browser),
        }
        ply.unlink()
        rows.append(row)
        print({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()})
    results = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}",
        "rows": rows,
    }
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "report.md", report_md(results))
    print(f"wrote {out / 'results.json'} and {out / 'report.md'}")
