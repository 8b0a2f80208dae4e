"""Train the trajectory classifier on synthetic clips and write its weights and validation figures.

    python apps/train_segmenter.py [--config FILE] [--set KEY=VALUE ...] [--quiet]
    python apps/train_segmenter.py --config segmentation/weights/segmenter.yaml --validate-only

Writes the weights (``out``, default segmentation/weights/segmenter.pt), the resolved training
configuration (``<out stem>.yaml``) and the validation figures and training curve
(``<out stem>.json``). Generated clips are cached under ``cache`` and reused by later runs.
``--validate-only`` trains nothing: it recomputes the validation figures of the weights in ``out``
and rewrites them in ``<out stem>.json`` and in the weights file (the weights stay as they are).
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import os

# one BLAS thread per process: the work is split over processes, and idle threads spinning on a
# shared machine cost more CPU time than they save
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import resource
import time
from pathlib import Path

import _bootstrap  # noqa: F401
import torch

from common.atomic import atomic_write_json
from common.config import add_config_arguments, load_config, save_config, to_dict
from segmentation.masks import save_classifier
from segmentation.synthdata import available_sources
from segmentation.training import (
    SegmenterTrainConfig,
    build_cache,
    evaluate,
    load_windows,
    pixel_validation,
    provenance,
    train_segmenter,
)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--validate-only",
        action="store_true",
        help="recompute the validation figures of the existing weights in `out` (no training)",
    )
    args = parser.parse_args()
    cfg = load_config(SegmenterTrainConfig, args.config, args.overrides)
    progress = not args.quiet
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if args.validate_only:
        validate_only(cfg, out, progress)
        return
    wall0, cpu0 = time.time(), time.process_time()
    train_paths = build_cache(cfg, "train", progress=progress)
    val_paths = build_cache(cfg, "val", progress=progress)
    gen_children = resource.getrusage(resource.RUSAGE_CHILDREN)
    train_windows, val_windows = load_windows(train_paths), load_windows(val_paths)
    model, history = train_segmenter(cfg, train_windows, val_windows, progress=progress)
    final, pixels = validation_figures(model, cfg, val_windows, progress)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    sources = {}
    for w in train_windows:
        for k in ("tracks", "cameras", "depth"):
            key = f"{k}:{w.info[k]}"
            sources[key] = sources.get(key, 0) + 1
    info = {
        "trained_on": "synthetic clips from recon.synthetic.make_clip",
        "train_windows": len(train_windows),
        "val_windows": len(val_windows),
        "geometry_sources": sources,
        "real_stages_available": available_sources(),
        "validation_tracks": final,
        "validation_pixels": pixels,
        "history": history,
        "cpu_s": {
            "main": time.process_time() - cpu0,
            "workers": gen_children.ru_utime + gen_children.ru_stime,
            "total": time.process_time() - cpu0 + children.ru_utime + children.ru_stime,
        },
        "wall_s": time.time() - wall0,
        "threads": cfg.threads,
        "workers": cfg.workers,
        "trained_with": provenance(),
    }
    payload = {
        "train_config": to_dict(cfg),
        "validation_tracks": final,
        "validation_pixels": pixels,
        "trained_with": info["trained_with"],
    }
    save_classifier(out, model, cfg.features, payload)
    save_config(cfg, out.with_suffix(".yaml"))
    atomic_write_json(out.with_suffix(".json"), info)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    print_figures(final, pixels)


def validation_figures(
    model, cfg: SegmenterTrainConfig, val_windows: list, progress: bool
) -> tuple[dict, dict]:
    """The track figures on the validation windows and the pixel figures on the validation clips."""
    return evaluate(model, val_windows, cfg.threshold), pixel_validation(
        model, cfg, progress=progress
    )


def print_figures(final: dict, pixels: dict) -> None:
    print(f"validation tracks: {final}")
    print(f"validation pixels: coarse {pixels['coarse']} refined {pixels.get('refined')}")


def validate_only(cfg: SegmenterTrainConfig, out: Path, progress: bool) -> None:
    """Recompute the validation figures of the weights in ``out`` and rewrite them."""
    from common.atomic import read_json
    from segmentation.masks import load_classifier

    if not out.is_file():
        raise SystemExit(f"{out} does not exist: train the weights first (without --validate-only)")
    model, features, payload_info = load_classifier(out)
    val_windows = load_windows(build_cache(cfg, "val", progress=progress))
    final, pixels = validation_figures(model, cfg, val_windows, progress)
    figures = {
        "validation_tracks": final,
        "validation_pixels": pixels,
        "validated_with": provenance(),
    }
    summary = out.with_suffix(".json")
    info = read_json(summary) if summary.is_file() else {}
    save_classifier(out, model, features, {**payload_info, **figures})
    atomic_write_json(summary, {**info, **figures})
    print(f"rewrote the validation figures in {summary} and {out}")
    print_figures(final, pixels)


if __name__ == "__main__":
    main()
