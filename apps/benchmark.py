"""Benchmarks: camera recovery, dynamic masks, static-scene reconstruction and rasterizer speed.

    python apps/benchmark.py raster  --out DIR [--configs 50k@427x240,...]
    python apps/benchmark.py cameras --davis-root ROOT [--sequences a,b] --out DIR
    python apps/benchmark.py masks   --davis-root ROOT [--sequences a,b] --out DIR
    python apps/benchmark.py recon   --davis-root ROOT [--split das3r|all] [--preset fast|default]
                                     --out DIR
    python apps/benchmark.py viewer  --out DIR [--sizes 200000,12000] [--no-browser]

Each writes DIR/results.json and DIR/report.md.
"""

from __future__ import annotations

import argparse
import importlib

import _bootstrap  # noqa: F401

# subcommand -> module providing add_arguments(parser) and run(args)
SUBCOMMANDS = {
    "raster": (
        "splatting.benchmark",
        "speed and memory of the Gaussian rasterizer (forward, backward)",
    ),
    "cameras": (
        "recon.benchmark",
        "camera path, registration and accuracy on DAVIS and synthetic clips",
    ),
    "masks": (
        "segmentation.benchmark",
        "dynamic-mask accuracy / IoU / precision / recall on DAVIS",
    ),
    "recon": (
        "stillsplat.benchmark",
        "static-scene PSNR/SSIM with predicted vs ground-truth masks",
    ),
    "viewer": (
        "stillsplat.viewer.benchmark",
        "viewer time to first frame and frame rate in headless Chromium",
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name != module_name:
                raise
            p.set_defaults(unavailable=f"the {name} benchmark is not available in this version")
            continue
        module.add_arguments(p)
        modules[name] = module
    args = parser.parse_args()
    if getattr(args, "unavailable", None):
        parser.error(args.unavailable)
    modules[args.command].run(args)


if __name__ == "__main__":
    main()
