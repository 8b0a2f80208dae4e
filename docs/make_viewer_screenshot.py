"""Regenerate docs/viewer.png: the viewer on an output folder, photographed in headless Chromium.

    python docs/make_viewer_screenshot.py           # on a synthetic output folder (out/viewer-demo)
    python docs/make_viewer_screenshot.py out/demo  # on a real one, e.g. from reconstruct.py --demo

Needs Chromium and playwright (pip install -e '.[browser]'; apt-get install chromium).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "out", nargs="?", help="output folder to show (default: write a synthetic one)"
    )
    parser.add_argument(
        "--png", default=str(ROOT / "docs" / "viewer.png"), help="where to write the picture"
    )
    args = parser.parse_args()
    out = args.out
    if out is None:
        sys.path.insert(0, str(ROOT))
        from stillsplat.viewer.synthetic import write_synthetic_out

        out = str(write_synthetic_out(ROOT / "out" / "viewer-demo"))
    cmd = [sys.executable, str(ROOT / "apps" / "view.py"), out, "--screenshot", args.png, "--quiet"]
    cmd += ["--show-dynamic", "--frustum-images", "frame + dynamic mask", "--size", "1400x800"]
    return subprocess.call(cmd)


if __name__ == "__main__":
    sys.exit(main())
