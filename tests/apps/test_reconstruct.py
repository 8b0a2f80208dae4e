"""The reconstruct command line: --demo, errors for bad input."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from recon.evaluate import camera_errors
from recon.types import Cameras
from splatting.losses import psnr

REPO = Path(__file__).resolve().parents[2]
APP = REPO / "apps" / "reconstruct.py"


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, str(APP), *map(str, args)], capture_output=True, text=True, cwd=cwd
    )


TINY_DEMO = (
    "--demo",
    "--quiet",
    "--set",
    "demo.num_frames=6",
    "--set",
    "scene.width=128",
    "--set",
    "splat.width=128",
    "--set",
    "splat.train.iterations=30",
    "--set",
    "tracks.grid=[32,18]",
    "--set",
    "splat.init.max_points=3000",
)


@pytest.mark.slow
def test_demo_small(tmp_path):
    out = tmp_path / "demo"
    res = run(*TINY_DEMO, "--out", out)
    assert res.returncode == 0, res.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    # the truth metrics are those of the files: renders against the generator's static views,
    # estimated against true cameras
    renders = [cv2.imread(str(p))[..., ::-1] for p in sorted((out / "renders").glob("*.png"))]
    truth = [cv2.imread(str(p))[..., ::-1] for p in sorted((out / "input/gt/static").glob("*.png"))]
    assert len(renders) == len(truth) == 6
    h, w = renders[0].shape[:2]
    psnrs = [
        psnr(
            torch.from_numpy(r.copy()).float() / 255,
            torch.from_numpy(cv2.resize(t, (w, h), interpolation=cv2.INTER_AREA)).float() / 255,
        )
        for r, t in zip(renders, truth)
    ]
    assert metrics["static_psnr_vs_truth"] == pytest.approx(np.mean(psnrs), abs=2e-3)
    assert metrics["static_psnr_vs_truth_seen"] >= metrics["static_psnr_vs_truth"] - 1e-3
    assert 0 < metrics["never_seen_fraction"] < 0.5
    errors = camera_errors(
        Cameras.load(out / "cameras.json"), Cameras.load(out / "input/gt/cameras.json")
    )
    for k in ("rot_err_deg_median", "rot_err_deg_max", "focal_err_rel"):
        assert metrics["cameras_vs_truth"][k] == pytest.approx(errors[k], abs=1e-4), k
    assert all(o["speed_px"] > 0 for o in metrics["demo"]["objects"])
    assert set(metrics["mask_metrics"]) == {"refined", "coarse"}
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["demo"]["num_frames"] == 6 and saved["scene"]["width"] == 128


@pytest.mark.slow
def test_training_seed_varies_the_training_alone(tmp_path):
    outs = [tmp_path / "a", tmp_path / "b"]
    for out, seed in zip(outs, (0, 1)):
        res = run(
            *TINY_DEMO,
            "--set",
            "splat.train.iterations=5",
            "--set",
            f"splat.train.seed={seed}",
            "--out",
            out,
        )
        assert res.returncode == 0, res.stderr
    a, b = outs
    assert (a / "input" / "demo.json").read_text() == (b / "input" / "demo.json").read_text()
    assert np.array_equal(np.load(a / "masks.npz")["final"], np.load(b / "masks.npz")["final"])
    assert (a / "gaussians.ply").read_bytes() != (b / "gaussians.ply").read_bytes()


def test_missing_scene_is_a_clear_error(tmp_path):
    res = run(tmp_path / "nothing-here", "--out", tmp_path / "o")
    assert res.returncode != 0 and "nothing-here" in res.stderr and "does not exist" in res.stderr


def test_corrupt_frame_names_the_file(tmp_path):
    scene = tmp_path / "frames"
    scene.mkdir()
    for i in range(3):
        cv2.imwrite(str(scene / f"{i:05d}.png"), np.full((40, 60, 3), 60 * i, np.uint8))
    (scene / "00003.png").write_bytes(b"not an image")
    res = run(scene, "--out", tmp_path / "o")
    assert res.returncode != 0 and "00003.png" in res.stderr


def test_bad_override_is_a_clear_error(tmp_path):
    res = run("--demo", "--out", tmp_path / "o", "--set", "splat.train.iterationz=3")
    assert res.returncode == 2 and "iterationz" in res.stderr


def test_help_explains():
    res = run("--help")
    assert res.returncode == 0 and "--masks" in res.stdout and "--demo" in res.stdout


@pytest.mark.slow
def test_each_sequence_of_a_davis_root_gets_its_own_default_folder(tmp_path, monkeypatch):
    import importlib.util

    import stillsplat.pipeline

    monkeypatch.syspath_prepend(str(APP.parent))  # the app imports its _bootstrap
    spec = importlib.util.spec_from_file_location("reconstruct_app", APP)
    app = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(app)
    runs = []
    monkeypatch.setattr(
        stillsplat.pipeline, "run_pipeline", lambda scene, out, cfg, **kw: runs.append(out) or {}
    )
    monkeypatch.chdir(tmp_path)
    for seq in ("a", "b"):
        assert app.main(["DAVIS", "--quiet", "--set", f"scene.sequence={seq}"]) == 0
    assert runs == [Path("out") / "a", Path("out") / "b"]
