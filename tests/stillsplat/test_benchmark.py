"""The reconstruction benchmark on two tiny synthetic scenes: locally, and as Ray tasks."""

import json
from pathlib import Path

import numpy as np
import pytest

from recon.synthetic import SyntheticConfig, make_clip, write_clip
from stillsplat.benchmark import SceneSpec, run_benchmark, write_recon_reports

REPO = Path(__file__).resolve().parents[2]

TINY = [
    "scene.width=96",
    "tracks.grid=[24,14]",
    "splat.width=96",
    "splat.frame_stride=1",
    "splat.init.max_points=1500",
    "splat.train.iterations=20",
    "splat.train.sh_degree=0",
    "splat.train.densify.start=5",
    "splat.train.densify.every=5",
]


def two_scenes(tmp_path: Path) -> list[SceneSpec]:
    specs = []
    for seed in (0, 1):
        clip = make_clip(
            seed,
            SyntheticConfig(
                width=96, height=54, num_frames=5, num_objects=1, camera_motion="sideways"
            ),
        )
        specs.append(
            SceneSpec(f"synthetic{seed}", str(write_clip(clip, tmp_path / f"scene{seed}")))
        )
    return specs


def check_results(results: dict, out: Path) -> None:
    assert set(results["sequences"]) == {"synthetic0", "synthetic1"}
    for r in results["sequences"].values():
        assert set(r["timing"]) == {"pred", "gt", "none"}
        assert np.isfinite(r["pred_vs_gt"]["psnr"]) and 0 < r["pred_vs_gt"]["ssim"] <= 1
        assert all(np.isfinite(v) for v in r["static_psnr"].values())
    saved = json.loads((out / "results.json").read_text())
    m = saved["mean"]
    expected = np.mean([r["pred_vs_gt"]["psnr"] for r in results["sequences"].values()])
    assert m["pred_vs_gt"]["psnr"] == pytest.approx(expected, abs=1e-3)
    assert set(m) == {"pred_vs_gt", "none_vs_gt", "static_psnr"}


@pytest.mark.slow
def test_recon_benchmark_locally_writes_results_and_reports(tmp_path):
    out = tmp_path / "bench"
    results = run_benchmark(two_scenes(tmp_path), out, str(REPO / "configs" / "fast.yaml"), TINY)
    check_results(results, out)
    write_recon_reports(results, out, "all")
    md = (out / "report.md").read_text()
    assert "synthetic0" in md and "28.90" in md  # the paper's all-sequence figure beside ours
    html = (out / "report.html").read_text()
    assert "<img" in html
    assert any(out.rglob("*.png"))


def test_recon_benchmark_gives_its_runs_absolute_paths(tmp_path, monkeypatch):
    # Ray workers, on another machine or started in another folder, do not share the caller's
    # working directory: relative scene, output and preset paths must reach them resolved
    import stillsplat.benchmark as bench

    seen = []

    def fake_run(spec, out, preset, overrides, quiet=True):
        seen.append((spec.path, out, preset))
        figures = {"psnr": 30.0, "ssim": 0.9}
        return {
            "pred_vs_gt": figures,
            "none_vs_gt": figures,
            "static_psnr": {m: 30.0 for m in bench.RUNS},
            "timing": {},
        }

    monkeypatch.setattr(bench, "run_recon_sequence", fake_run)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "p.yaml").write_text("{}\n")
    monkeypatch.chdir(tmp_path)
    results = run_benchmark([SceneSpec("a", "scenes/a")], Path("bench"), "configs/p.yaml", [])
    ((path, out, preset),) = seen
    assert path == str(tmp_path / "scenes" / "a") and out == tmp_path / "bench" / "runs" / "a"
    assert preset == str(tmp_path / "configs" / "p.yaml")
    assert results["preset"] == "configs/p.yaml"  # reported as given
    assert (tmp_path / "bench" / "results.json").is_file()


@pytest.mark.slow
def test_recon_benchmark_as_ray_tasks(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is optional: pip install 'stillsplat[ray]'")
    out = tmp_path / "bench"
    try:
        results = run_benchmark(
            two_scenes(tmp_path), out, str(REPO / "configs" / "fast.yaml"), TINY, backend="ray"
        )
    finally:
        ray.shutdown()
    check_results(results, out)
    assert results["timing"]["backend"] == "ray"


@pytest.mark.slow
def test_recon_benchmark_takes_the_davis_resolution_from_the_settings(tmp_path):
    import subprocess
    import sys

    root = tmp_path / "davis"
    (root / "JPEGImages" / "1080p" / "dog").mkdir(parents=True)
    app = [
        sys.executable,
        str(REPO / "apps" / "benchmark.py"),
        "recon",
        "--davis-root",
        str(root),
        "--out",
        str(tmp_path / "b"),
    ]
    r = subprocess.run([*app, "--sequences", "dog"], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert (
        "480p does not exist (resolutions here: 1080p)" in r.stderr
        and "scene.resolution" in r.stderr
    )
    r = subprocess.run(
        [*app, "--sequences", "cat", "--set", "scene.resolution=1080p"],
        capture_output=True,
        text=True,
    )
    assert (
        "sequences ['cat'] not found under" in r.stderr
        and "1080p" in r.stderr
        and "dog" in r.stderr
    )
