"""Interactive viewer for a stillsplat output folder (or any INRIA-layout 3DGS .ply), in the
browser.

    python apps/view.py OUT                    # then open http://127.0.0.1:8080
    python apps/view.py OUT --host 0.0.0.0     # reachable from other machines (no authentication!)
    python apps/view.py model.ply              # a bare PLY, with or without a staticness property
    python apps/view.py OUT --screenshot docs/viewer.png  # save a picture and exit (needs Chromium)

OUT is a folder written by apps/reconstruct.py: gaussians.ply is required; cameras.json,
colmap/sparse/0/points3D.txt, frames/, masks/, masks_coarse/, renders/ and metrics.json are shown
when present. The panel toggles the Gaussians judged dynamic (sigmoid(staticness) < 0.5, drawn in
magenta), the SfM points and the camera frustums; it switches the frustum images between frames,
frames with the dynamic mask, and renders; a slider steps through the frames; clicking a frustum
looks through that camera. Files larger than --max-splats Gaussians are randomly subsampled (the
panel says so). Only files inside OUT are read.
"""

from __future__ import annotations

import argparse
import sys
import time

import _bootstrap  # noqa: F401

from stillsplat.viewer.app import IMAGE_MODES, Viewer, available_image_modes
from stillsplat.viewer.load import ViewerConfig, ViewerInputError, load_viewer_scene


def build_parser() -> argparse.ArgumentParser:
    d = ViewerConfig()
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("path", help="output folder of apps/reconstruct.py, or a .ply file")
    p.add_argument(
        "--host", default=d.host, help=f"interface to bind (default {d.host}: this machine only)"
    )
    p.add_argument(
        "--port",
        type=int,
        default=d.port,
        help=f"port (default {d.port}; the next free one if taken)",
    )
    p.add_argument(
        "--max-splats",
        type=int,
        default=d.max_splats,
        help=(
            "level-of-detail cap: show at most this many Gaussians, "
            f"randomly chosen (default {d.max_splats:,})"
        ),
    )
    p.add_argument(
        "--max-points",
        type=int,
        default=d.max_points,
        help=f"cap on SfM points (default {d.max_points:,})",
    )
    p.add_argument(
        "--max-frustums",
        type=int,
        default=d.max_frustums,
        help=f"cap on camera frustums drawn (default {d.max_frustums})",
    )
    p.add_argument(
        "--thumb-width",
        type=int,
        default=d.thumb_width,
        help=f"width of frustum images (default {d.thumb_width})",
    )
    p.add_argument(
        "--show-dynamic", action="store_true", help="start with the dynamic Gaussians shown"
    )
    p.add_argument(
        "--frustum-images",
        choices=list(IMAGE_MODES),
        help="what the camera frustums show at start (default: the frames, when there are any)",
    )
    p.add_argument(
        "--screenshot",
        metavar="PNG",
        help="save a screenshot of the viewer in headless Chromium and exit",
    )
    p.add_argument(
        "--size", default="1400x800", help="screenshot size WIDTHxHEIGHT (default 1400x800)"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=180.0,
        help="seconds to wait for the screenshot (default 180)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"error: --size {text!r} must look like 1400x800") from None
    return w, h


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("max_splats", "max_points", "max_frustums", "thumb_width"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1")
    config = ViewerConfig(
        host=args.host,
        port=args.port,
        max_splats=args.max_splats,
        max_points=args.max_points,
        max_frustums=args.max_frustums,
        thumb_width=args.thumb_width,
        verbose=not args.quiet,
    )
    if args.screenshot:
        from stillsplat.viewer import browser

        reason = browser.unavailable_reason()
        if reason:
            raise SystemExit(f"error: --screenshot needs a headless browser: {reason}")
        width, height = _size(args.size)
        config.host, config.port = "127.0.0.1", browser.free_port()
    t0 = time.monotonic()
    try:
        scene = load_viewer_scene(args.path, config)
    except ViewerInputError as e:
        raise SystemExit(f"error: {e}") from None

    viewer = Viewer(scene, config)
    viewer.show_dynamic.value = bool(args.show_dynamic)
    if args.frustum_images:
        modes = available_image_modes(scene)
        if args.frustum_images not in modes:
            viewer.stop()
            raise SystemExit(
                f"error: --frustum-images {args.frustum_images!r} "
                f"needs files {args.path} lacks; available: {modes}"
            )
        viewer.image_mode.value = args.frustum_images
    try:
        if args.screenshot:
            ready_s = time.monotonic() - t0
            times = browser.screenshot(
                viewer, args.screenshot, width=width, height=height, timeout_s=args.timeout
            )
            print(
                f"wrote {args.screenshot}: {len(scene.splats):,} Gaussians shown; "
                f"viewer ready after {ready_s:.1f} s, "
                f"settled frame after {ready_s + times['frame_s']:.1f} s (wall clock)"
            )
            return 0
        print(f"viewer at {viewer.url} (Ctrl+C to stop)")
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return 0
    finally:
        viewer.stop()


if __name__ == "__main__":
    sys.exit(main())
