"""Static-scene reconstruction benchmark (the paper's protocol, after DAS3R).

    python apps/benchmark.py recon --davis-root ROOT [--split das3r|all] [--sequences a,b]
                                   [--preset fast|default] --out DIR [--backend local|ray]

Per sequence: the pipeline runs with predicted masks; then, with the same cameras, depth, settings
and seed, once with the ground-truth masks and once with no masks (plain 3DGS). Every input view
is rendered from the three models. Reported: PSNR/SSIM of the predicted-mask renders against the
GT-mask renders (and of the no-mask renders, for context), and PSNR of each against the input
frames on GT-static pixels. Means are over views, then sequences.
"""

from __future__ import annotations

import argparse
import html
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from common.atomic import atomic_write_json, atomic_write_text, read_json

ROOT = Path(__file__).resolve().parents[1]
DAS3R_SPLIT = [
    "blackswan",
    "camel",
    "car-shadow",
    "dog",
    "horsejump-high",
    "motocross-jump",
    "parkour",
    "soapbox",
]
PAPER = {"das3r": {"psnr": 30.60, "ssim": 0.933}, "all": {"psnr": 28.90, "ssim": 0.903}}
RUNS = ("pred", "gt", "none")


@dataclass
class SceneSpec:
    name: str
    path: str
    overrides: list[str] = field(default_factory=list)


def _images(folder: Path) -> np.ndarray:
    files = sorted(folder.glob("*.png"))
    return np.stack([cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files])


def _masks(folder: Path) -> np.ndarray:
    return np.stack(
        [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127 for f in sorted(folder.glob("*.png"))]
    )


def run_recon_sequence(
    spec: SceneSpec, out: Path, preset: str, overrides: list[str], quiet: bool = True
) -> dict:
    """Three trainings of one scene and their comparison; returns the sequence's results."""
    import torch

    from common.config import load_config
    from splatting.losses import psnr, ssim
    from stillsplat.pipeline import PipelineConfig, run_pipeline

    torch.set_num_threads(
        max(1, int(os.environ.get("STILLSPLAT_THREADS", torch.get_num_threads())))
    )
    timing = {}
    for mode in RUNS:
        cfg = load_config(PipelineConfig, preset, [*spec.overrides, *overrides, f"masks={mode}"])
        t0, c0 = time.perf_counter(), time.process_time()
        geometry = None if mode == "pred" else out / "pred"
        run_pipeline(spec.path, out / mode, cfg, quiet=quiet, geometry_from=geometry)
        timing[mode] = {
            "wall_s": round(time.perf_counter() - t0, 1),
            "cpu_s": round(time.process_time() - c0, 1),
        }
    renders = {m: torch.from_numpy(_images(out / m / "renders")).float() / 255 for m in RUNS}
    H, W = renders["gt"].shape[1:3]
    frames = _images_from_jpg(out / "pred" / "frames", W, H)
    gt_dyn = _masks(out / "gt" / "masks")
    static = torch.from_numpy(
        ~np.stack(
            [
                cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
                for m in gt_dyn
            ]
        )
    )
    frames_t = torch.from_numpy(frames).float() / 255

    def pair(a: str, b: str) -> dict:
        ps = [psnr(x, y) for x, y in zip(renders[a], renders[b])]
        ss = [float(ssim(x, y)) for x, y in zip(renders[a], renders[b])]
        return {
            "psnr": round(float(np.mean(np.minimum(ps, 99.0))), 3),
            "ssim": round(float(np.mean(ss)), 4),
        }

    res = {
        "pred_vs_gt": pair("pred", "gt"),
        "none_vs_gt": pair("none", "gt"),
        "static_psnr": {
            m: round(
                float(np.nanmean([psnr(r, f, s) for r, f, s in zip(renders[m], frames_t, static)])),
                3,
            )
            for m in RUNS
        },
        "frames": int(len(frames)),
        "train_size": [W, H],
        "timing": timing,
    }
    metrics = read_json(out / "pred" / "metrics.json")
    if "mask_metrics" in metrics:
        res["masks"] = metrics["mask_metrics"]["refined"]
    res["camera_path"] = metrics.get("cameras", {}).get("path")
    _strip(out, renders, frames, W, H)
    atomic_write_json(out / "result.json", res)
    return res


def _images_from_jpg(folder: Path, W: int, H: int) -> np.ndarray:
    files = sorted(folder.glob("*.jpg"))
    imgs = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
    return np.stack(
        [
            cv2.resize(i, (W, H), interpolation=cv2.INTER_AREA) if i.shape[:2] != (H, W) else i
            for i in imgs
        ]
    )


def _strip(out: Path, renders: dict, frames: np.ndarray, W: int, H: int) -> None:
    """input | predicted mask | predicted-mask render | GT-mask render | no-mask render (middle
    frame)."""
    i = len(frames) // 2
    mask = _masks(out / "pred" / "masks")[i]
    mask = cv2.resize(mask.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    overlay = frames[i].copy()
    overlay[mask] = (0.45 * overlay[mask] + 0.55 * np.array([255, 40, 40])).astype(np.uint8)
    tiles = [frames[i], overlay] + [(renders[m][i].numpy() * 255).astype(np.uint8) for m in RUNS]
    cv2.imwrite(
        str(out / "strip.jpg"), cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR)
    )


def mean_results(per_seq: dict[str, dict]) -> dict:
    seqs = list(per_seq.values())
    if not seqs:
        return {}

    def avg(path: list[str]) -> float:
        vals = []
        for s in seqs:
            v = s
            for p in path:
                v = v[p]
            vals.append(v)
        return round(float(np.nanmean(vals)), 4)

    return {
        "pred_vs_gt": {"psnr": avg(["pred_vs_gt", "psnr"]), "ssim": avg(["pred_vs_gt", "ssim"])},
        "none_vs_gt": {"psnr": avg(["none_vs_gt", "psnr"]), "ssim": avg(["none_vs_gt", "ssim"])},
        "static_psnr": {m: avg(["static_psnr", m]) for m in RUNS},
    }


def run_benchmark(
    specs: list[SceneSpec],
    out: Path,
    preset: str,
    overrides: list[str],
    backend: str = "local",
    ray_address: str | None = None,
    quiet: bool = True,
    jobs: int = 1,
) -> dict:
    # the runs get absolute paths: a Ray worker (on another machine, or started in another folder)
    # need not share this process's working directory
    out = Path(out).resolve()
    specs = [replace(s, path=str(Path(s.path).resolve())) for s in specs]
    config = str(Path(preset).resolve())
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    per_seq: dict[str, dict] = {}
    if backend == "ray":
        try:
            import ray
        except ImportError as e:
            raise SystemExit("--backend ray needs Ray: pip install 'stillsplat[ray]'") from e
        ray.init(
            address=ray_address,
            ignore_reinit_error=True,
            include_dashboard=False,
            log_to_driver=False,
        )
        remote = ray.remote(num_cpus=1)(run_recon_sequence)
        env = {"PYTHONPATH": str(ROOT)}
        refs = {
            s.name: remote.options(runtime_env={"env_vars": env}).remote(
                s, out / "runs" / s.name, config, overrides, quiet
            )
            for s in specs
        }
        for name, ref in refs.items():
            per_seq[name] = ray.get(ref)
            _print_sequence(name, per_seq[name])
    elif jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # one torch thread per sequence process: the sequences are the parallel work
        with ProcessPoolExecutor(
            jobs, mp_context=mp.get_context("spawn"), initializer=_one_thread
        ) as pool:
            futures = {
                s.name: pool.submit(
                    run_recon_sequence, s, out / "runs" / s.name, config, overrides, quiet
                )
                for s in specs
            }
            for name, fut in futures.items():
                per_seq[name] = fut.result()
                _print_sequence(name, per_seq[name])
    else:
        for s in specs:
            per_seq[s.name] = run_recon_sequence(s, out / "runs" / s.name, config, overrides, quiet)
            _print_sequence(s.name, per_seq[s.name])
    results = {
        "mean": mean_results(per_seq),
        "sequences": per_seq,
        "timing": {
            "wall_s": round(time.perf_counter() - t0, 1),
            "backend": backend,
            "jobs": jobs if backend == "local" else None,
            "sequence_cpu_s": round(sum(_cpu(r) for r in per_seq.values()), 1),
        },
        "preset": preset,
        "overrides": overrides,
    }
    atomic_write_json(out / "results.json", results)
    return results


def _one_thread() -> None:
    """Worker initializer of the local process pool (read by run_recon_sequence)."""
    os.environ["STILLSPLAT_THREADS"] = "1"


def _print_sequence(name: str, r: dict) -> None:
    print(f"{name}: pred vs GT {r['pred_vs_gt']}, none vs GT {r['none_vs_gt']}", flush=True)


def _cpu(r: dict) -> float:
    return float(sum(t.get("cpu_s", 0.0) for t in r.get("timing", {}).values()))


def _preset_summary(preset: str, overrides: list[str]) -> dict:
    from common.config import load_config
    from stillsplat.pipeline import PipelineConfig

    cfg = load_config(PipelineConfig, preset, overrides)
    return {
        "working width": cfg.scene.width,
        "max frames": cfg.scene.max_frames or "all",
        "frame stride (input)": cfg.scene.stride,
        "training width": cfg.splat.width or cfg.scene.width,
        "training frame stride": cfg.splat.frame_stride,
        "iterations": cfg.splat.train.iterations,
        "max Gaussians": cfg.splat.train.densify.max_gaussians,
    }


def write_recon_reports(results: dict, out: Path, split: str) -> None:
    m = results["mean"]
    paper = PAPER["das3r" if split == "das3r" else "all"]
    settings = _preset_summary(results["preset"], results["overrides"])
    lines = [
        "# Static-scene reconstruction benchmark",
        "",
        f"Split: **{split}** ({len(results['sequences'])} sequences). "
        "Ours on DAVIS-2016; the paper's figures are on DAVIS-2017.",
        f"Preset `{results['preset']}`: "
        + ", ".join(f"{k} {v}" for k, v in settings.items())
        + ".",
        "",
        "| method | PSNR vs GT-mask render | SSIM vs GT-mask render |",
        "|---|---|---|",
        f"| paper (DAVIS-2017, {split}) | {paper['psnr']:.2f} | {paper['ssim']:.3f} |",
        f"| ours, predicted masks | {m['pred_vs_gt']['psnr']:.2f} | "
        f"{m['pred_vs_gt']['ssim']:.3f} |",
        f"| ours, no masks (plain 3DGS) | {m['none_vs_gt']['psnr']:.2f} | "
        f"{m['none_vs_gt']['ssim']:.3f} |",
        "",
        "| sequence | pred vs GT PSNR | SSIM | none vs GT PSNR | SSIM | "
        "static PSNR pred / gt / none | mask IoU | cameras | minutes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in results["sequences"].items():
        iou = s.get("masks", {}).get("iou")
        mins = sum(t["wall_s"] for t in s["timing"].values()) / 60
        sp = s["static_psnr"]
        lines.append(
            f"| {name} | {s['pred_vs_gt']['psnr']:.2f} | {s['pred_vs_gt']['ssim']:.3f} | "
            f"{s['none_vs_gt']['psnr']:.2f} | {s['none_vs_gt']['ssim']:.3f} | "
            f"{sp['pred']:.2f} / {sp['gt']:.2f} / {sp['none']:.2f} | "
            f"{'' if iou is None else f'{iou:.1f}'} | {s.get('camera_path')} | {mins:.1f} |"
        )
    lines += [
        "",
        f"Total wall time: {results['timing']['wall_s'] / 60:.1f} min "
        f"({results['timing']['backend']} backend).",
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines))
    _write_html(results, out, split, paper, lines)


def _write_html(results: dict, out: Path, split: str, paper: dict, md_lines: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["sequences"])
    pred = [results["sequences"][n]["pred_vs_gt"]["psnr"] for n in names]
    none = [results["sequences"][n]["none_vs_gt"]["psnr"] for n in names]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(names) + 2), 3.5))
    x = np.arange(len(names))
    ax.bar(x - 0.2, pred, 0.4, label="predicted masks")
    ax.bar(x + 0.2, none, 0.4, label="no masks")
    ax.axhline(paper["psnr"], color="k", ls="--", lw=1, label=f"paper ({split}, DAVIS-2017)")
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylabel("PSNR vs GT-mask render (dB)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "psnr_per_sequence.png", dpi=110)
    plt.close(fig)
    body = "<pre>" + html.escape("\n".join(md_lines)) + "</pre>"
    body += '<p><img src="psnr_per_sequence.png" alt="per-sequence PSNR"></p>'
    body += (
        "<h2>input | predicted mask | predicted-mask render | GT-mask render | no-mask render</h2>"
    )
    for n in names:
        strip = Path("runs") / n / "strip.jpg"
        if (out / strip).is_file():
            body += (
                f'<h3>{html.escape(n)}</h3><img src="{strip.as_posix()}" style="max-width:100%">'
            )
    atomic_write_text(
        out / "report.html",
        "<!doctype html><meta charset=utf-8><title>stillsplat recon benchmark</title>"
        f"<body>{body}</body>",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--davis-root",
        type=Path,
        default=os.environ.get("DAVIS_ROOT"),
        help="DAVIS root (default $DAVIS_ROOT)",
    )
    p.add_argument(
        "--split",
        choices=["das3r", "all"],
        default="das3r",
        help="DAS3R's 8 sequences, or every sequence found",
    )
    p.add_argument("--sequences", help="comma-separated sequences (overrides --split)")
    p.add_argument(
        "--preset",
        default="fast",
        help="configs/<preset>.yaml (fast, default, quality) or a YAML path",
    )
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument(
        "--ray-address",
        default=None,
        help="address of an existing Ray cluster (default: start a local one)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override (repeatable)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="local backend: sequences run in this many processes at once (default 1)",
    )
    from segmentation.head import add_head_folds_argument

    add_head_folds_argument(p)
    p.add_argument("--verbose", action="store_true", help="show the pipeline's progress")


def resolve_preset(preset: str) -> str:
    path = Path(preset)
    if path.suffix in (".yaml", ".yml"):
        return str(path)
    path = ROOT / "configs" / f"{preset}.yaml"
    if not path.is_file():
        raise SystemExit(f"preset {preset!r}: {path} does not exist")
    return str(path)


def run(args: argparse.Namespace) -> None:
    from common.config import ConfigError, load_config
    from stillsplat.pipeline import PipelineConfig

    if args.davis_root is None:
        raise SystemExit("give --davis-root ROOT or set DAVIS_ROOT")
    root = Path(args.davis_root)
    if not (root / "JPEGImages").is_dir():
        raise SystemExit(f"{root} is not a DAVIS root (no JPEGImages/ inside)")
    preset = resolve_preset(args.preset)
    try:
        resolution = load_config(PipelineConfig, preset, args.overrides).scene.resolution
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from e
    seq_dir = root / "JPEGImages" / resolution
    if not seq_dir.is_dir():
        have = sorted(p.name for p in (root / "JPEGImages").iterdir() if p.is_dir())
        raise SystemExit(
            f"{seq_dir} does not exist (resolutions here: {', '.join(have) or 'none'}); "
            "pick one with --set scene.resolution=NAME"
        )
    available = sorted(p.name for p in seq_dir.iterdir() if p.is_dir())
    if args.sequences:
        names = [s.strip() for s in args.sequences.split(",") if s.strip()]
    elif args.split == "das3r":
        names = [s for s in DAS3R_SPLIT if s in available]
    else:
        names = available
    missing = [n for n in names if n not in available]
    if missing or not names:
        raise SystemExit(
            f"sequences {missing or names} not found under {seq_dir} (have {available})"
        )
    specs = [SceneSpec(n, str(root), [f"scene.sequence={n}"]) for n in names]
    if args.head_folds is not None:
        from segmentation.head import fold_head

        for spec in specs:
            spec.overrides.append(
                f"segmentation.head.weights={fold_head(args.head_folds, spec.name).resolve()}"
            )
    results = run_benchmark(
        specs,
        args.out,
        preset,
        args.overrides,
        args.backend,
        args.ray_address,
        quiet=not args.verbose,
        jobs=args.jobs,
    )
    write_recon_reports(
        results, args.out, "das3r" if (args.split == "das3r" and not args.sequences) else "all"
    )
    m = results["mean"]
    print(
        f"mean pred vs GT: PSNR {m['pred_vs_gt']['psnr']:.2f} SSIM {m['pred_vs_gt']['ssim']:.3f}; "
        f"none vs GT: PSNR {m['none_vs_gt']['psnr']:.2f}; wrote {args.out / 'report.md'}"
    )
