"""End-to-end runs of the pipeline on tiny synthetic scenes (a few seconds each)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from common.config import load_config
from recon.synthetic import SyntheticConfig, make_clip, write_clip
from recon.types import Cameras
from segmentation.metrics import sequence_metrics
from splatting.gaussians import load_ply
from stillsplat.pipeline import PipelineConfig, PipelineError, run_pipeline

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow  # every test runs the pipeline end to end

TINY = [
    "scene.width=128",
    "tracks.grid=[32,18]",
    "splat.width=128",
    "splat.init.max_points=3000",
    "splat.init.stride=3",
    "splat.train.iterations=40",
    "splat.train.sh_degree=1",
    "splat.train.densify.start=10",
    "splat.train.densify.every=10",
]


def tiny_cfg(*extra: str) -> PipelineConfig:
    return load_config(PipelineConfig, REPO / "configs" / "fast.yaml", [*TINY, *extra])


def tiny_clip(tmp_path: Path, seed: int = 0, **kw) -> Path:
    cfg = SyntheticConfig(width=128, height=72, num_frames=kw.pop("num_frames", 6), **kw)
    return write_clip(make_clip(seed, cfg), tmp_path / f"scene{seed}")


def check_outputs(out: Path, n: int) -> None:
    from plyfile import PlyData

    names = [p.name for p in PlyData.read(str(out / "gaussians.ply"))["vertex"].properties]
    for field in ["x", "y", "z", "f_dc_0", "opacity", "scale_0", "rot_0", "staticness"]:
        assert field in names
    cams = Cameras.load(out / "cameras.json")
    assert len(cams) == n and np.isfinite(cams.T_cam_world).all()
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        assert (out / "colmap" / "sparse" / "0" / f).is_file()
    images_txt = (out / "colmap" / "sparse" / "0" / "images.txt").read_text()
    assert sum(1 for line in images_txt.splitlines() if line and not line.startswith("#")) >= n
    for folder in ("masks", "masks_coarse", "renders", "frames"):
        assert len(list((out / folder).iterdir())) == n, folder
    mask = cv2.imread(str(out / "masks" / "00000.png"), cv2.IMREAD_GRAYSCALE)
    assert mask is not None and set(np.unique(mask)) <= {0, 255}
    depth = np.load(out / "depth.npz")
    assert depth["depth"].shape[0] == n
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["gaussians"] == len(load_ply(out / "gaussians.ply")["means"])
    assert set(metrics["stages"]) >= {"tracks", "cameras", "depth", "masks", "splat", "renders"}


def test_pipeline_outputs_on_a_tiny_clip(tmp_path):
    scene = tiny_clip(tmp_path, num_objects=1, camera_motion="sideways")
    metrics = run_pipeline(scene, tmp_path / "out", tiny_cfg(), quiet=True)
    check_outputs(tmp_path / "out", 6)
    # the mask metrics are those of the written masks against the scene's own
    pred = np.stack(
        [
            cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0
            for p in sorted((tmp_path / "out" / "masks").glob("*.png"))
        ]
    )
    truth = np.stack(
        [
            cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0
            for p in sorted((scene / "masks").glob("*.png"))
        ]
    )
    expected = sequence_metrics(pred, truth)
    for k, v in expected.items():
        assert metrics["mask_metrics"]["refined"][k] == pytest.approx(v), k
    # the saved configuration holds what the stages depend on: no run flags, no demo scene
    saved = yaml.safe_load((tmp_path / "out" / "config.yaml").read_text())
    assert "demo" not in saved and "progress" not in saved["segmentation"]
    assert saved["splat"]["train"]["iterations"] == 40
    assert np.isfinite(metrics["psnr_static_vs_input"])


def test_rerun_reuses_stages_and_changed_setting_reruns_training(tmp_path, capsys):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    run_pipeline(scene, tmp_path / "out", tiny_cfg("masks=gt"), quiet=True)
    before = (tmp_path / "out" / "gaussians.ply").read_bytes()
    run_pipeline(scene, tmp_path / "out", tiny_cfg("masks=gt"))
    log = capsys.readouterr().out
    assert "[cameras] reusing" in log and "[splat] reusing" in log
    assert (tmp_path / "out" / "gaussians.ply").read_bytes() == before
    stale = (
        tmp_path / "out" / "cache" / "train-0123456789ab.pt"
    )  # an interrupted run's, other settings
    stale.parent.mkdir(exist_ok=True)
    stale.write_bytes(b"x")
    run_pipeline(scene, tmp_path / "out", tiny_cfg("masks=gt", "splat.train.iterations=20"))
    log = capsys.readouterr().out
    assert "[depth] reusing" in log and "[splat] running" in log
    assert not list(stale.parent.glob("train-*.pt"))  # a finished training leaves no checkpoint


def test_a_moved_scene_reuses_every_stage(tmp_path, capsys):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    run_pipeline(scene, tmp_path / "out", tiny_cfg("masks=gt"), quiet=True)
    before = (tmp_path / "out" / "gaussians.ply").read_bytes()
    moved = scene.rename(tmp_path / "moved")
    run_pipeline(moved, tmp_path / "out", tiny_cfg("masks=gt"))
    log = capsys.readouterr().out
    for stage in ("frames", "tracks", "cameras", "depth", "masks", "splat", "renders"):
        assert f"[{stage}] reusing" in log, stage
    assert (tmp_path / "out" / "gaussians.ply").read_bytes() == before
    info = json.loads((tmp_path / "out" / "scene.json").read_text())
    assert info["source"] == str(moved)
    # the loading notes name the scene's new place too
    assert any(str(moved) in n for n in info["notes"]) and not any(
        str(scene) in n for n in info["notes"]
    )
    # the same names with other content still recompute
    first = sorted((moved / "images").iterdir())[0]
    img = cv2.imread(str(first))
    cv2.imwrite(str(first), 255 - img)
    run_pipeline(moved, tmp_path / "out", tiny_cfg("masks=gt"))
    assert "[frames] running" in capsys.readouterr().out


def test_loading_notes_and_a_long_clip_hint_are_printed(tmp_path, capsys, monkeypatch):
    import stillsplat.pipeline as pipeline_module

    scene = tiny_clip(tmp_path, seed=3, num_frames=5)
    (scene / "images" / "notes.txt").write_text("not a frame")
    monkeypatch.setattr(pipeline_module, "LONG_CLIP_FRAMES", 4)
    pipe = pipeline_module.Pipeline(scene, tmp_path / "out", tiny_cfg())
    pipe.out.mkdir()
    assert len(pipe.stage_frames()) == 5
    log = capsys.readouterr().out
    assert "[frames] ignored 1 non-image file(s)" in log and "notes.txt" in log
    assert "[frames] 5 frames:" in log and "scene.stride" in log
    quiet = pipeline_module.Pipeline(scene, tmp_path / "out2", tiny_cfg(), quiet=True)
    quiet.out.mkdir()
    quiet.stage_frames()
    assert capsys.readouterr().out == ""


def test_masks_none_and_gt_need_gt(tmp_path):
    scene = tiny_clip(tmp_path, seed=2, num_objects=1)
    (scene / "masks").rename(scene / "elsewhere")
    with pytest.raises(PipelineError, match="ground-truth masks"):
        run_pipeline(scene, tmp_path / "gt", tiny_cfg("masks=gt"), quiet=True)
    run_pipeline(scene, tmp_path / "none", tiny_cfg("masks=none"), quiet=True)
    masks = np.load(tmp_path / "none" / "masks.npz")["final"]
    assert not masks.any()


def test_static_camera_clip(tmp_path):
    scene = tiny_clip(tmp_path, seed=3, camera_motion="static", num_objects=1)
    run_pipeline(scene, tmp_path / "out", tiny_cfg(), quiet=True)
    check_outputs(tmp_path / "out", 6)
    cams = Cameras.load(tmp_path / "out" / "cameras.json")
    centres = np.stack([np.linalg.inv(T)[:3, 3] for T in cams.T_cam_world])
    assert cams.info["path"] == "rotation_only" and np.ptp(centres, axis=0).max() < 1e-6


def test_frame_filling_object(tmp_path):
    # a box close to the camera: more than half of every frame is the moving object
    scene = tiny_clip(
        tmp_path, seed=10, num_objects=1, object_size_range=(0.9, 0.9), object_kinds=("box",)
    )
    shares = [cv2.imread(str(p), 0).mean() / 255 for p in sorted((scene / "masks").iterdir())]
    assert min(shares) > 0.5, shares
    run_pipeline(scene, tmp_path / "out", tiny_cfg(), quiet=True)
    check_outputs(tmp_path / "out", 6)


def test_interrupted_run_resumes(tmp_path):
    scene = tiny_clip(tmp_path, seed=5, num_objects=1)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        str(REPO / "apps" / "reconstruct.py"),
        str(scene),
        "--out",
        str(out),
        "--quiet",
        "--config",
        str(REPO / "configs" / "fast.yaml"),
    ]
    sets = [*TINY, "masks=gt", "splat.train.iterations=60", "splat.train.checkpoint_every=10"]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(cmd, env=env)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if list((out / "cache").glob("train-*.pt")) if (out / "cache").is_dir() else []:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "gaussians.ply").exists()
    # what a kill inside a write leaves (the kill above may or may not have hit one)
    leftover = out / "cache" / ".train-0123.pt.a1b2c3d4.tmp"
    leftover.write_bytes(b"half a checkpoint")
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    resumed = load_ply(out / "gaussians.ply")
    assert not leftover.exists() and not list(out.rglob(".*.tmp"))
    stages = json.loads((out / "stages.json").read_text())
    info = stages["splat"]["info"]
    assert (
        info["resumed_from_step"] >= 10 and info["train_wall_s"] > 0
    )  # it continued the checkpoint
    # the same training from scratch on the same inputs gives the same model
    for k in ("splat", "renders"):
        stages.pop(k)
    (out / "stages.json").write_text(json.dumps(stages))
    (out / "gaussians.ply").unlink()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    fresh = load_ply(out / "gaussians.ply")
    assert json.loads((out / "stages.json").read_text())["splat"]["info"]["resumed_from_step"] == 0
    for k in fresh:
        assert np.allclose(fresh[k].numpy(), resumed[k].numpy(), atol=1e-5), k


def test_pose_refinement_with_a_frame_stride_and_no_stale_refined_poses(tmp_path):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    out = tmp_path / "out"
    assert tiny_cfg().splat.frame_stride == 2  # the fast preset trains on every other frame
    run_pipeline(scene, out, tiny_cfg("masks=gt", "splat.train.pose_refine=true"), quiet=True)
    refined = Cameras.load(out / "cameras_refined.json")
    cams = Cameras.load(out / "cameras.json")
    assert len(refined) == len(cams) == 6
    # the frames skipped by the stride keep their poses, the trained ones were refined
    assert np.allclose(refined.T_cam_world[1::2], cams.T_cam_world[1::2], atol=1e-6)
    assert not np.allclose(refined.T_cam_world[::2], cams.T_cam_world[::2], atol=1e-9)
    # a later run without refinement (and at another size) must not render with those poses
    run_pipeline(scene, out, tiny_cfg("masks=gt", "splat.width=96"), quiet=True)
    assert not (out / "cameras_refined.json").exists()
    render = cv2.imread(str(out / "renders" / "00000.png"))
    assert render.shape[1] == 96


def test_masks_rerun_when_the_weights_file_changes(tmp_path, capsys):
    import torch

    from segmentation.masks import DEFAULT_WEIGHTS

    weights = tmp_path / "w.pt"
    weights.write_bytes(DEFAULT_WEIGHTS.read_bytes())
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    cfg = tiny_cfg(f"segmentation.weights={weights}")
    run_pipeline(scene, tmp_path / "out", cfg, quiet=True)
    run_pipeline(scene, tmp_path / "out", cfg)
    assert "[masks] reusing" in capsys.readouterr().out
    payload = torch.load(weights, weights_only=True)  # the same path, retrained content
    payload["info"] = {**payload.get("info", {}), "retrained": True}
    torch.save(payload, weights)
    run_pipeline(scene, tmp_path / "out", cfg)
    assert "[masks] running" in capsys.readouterr().out


def test_cameras_that_leave_out_the_parallax_are_reported(tmp_path, capsys):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1, camera_motion="sideways", num_frames=12)
    # a rotation-only model of a camera that moves sideways explains little of the tracked motion
    run_pipeline(scene, tmp_path / "rot", tiny_cfg("masks=gt", "cameras.paths=[rotation_only]"))
    log = capsys.readouterr().out
    support = Cameras.load(tmp_path / "rot" / "cameras.json").info["track_support"]
    assert support["fundamental"] - support["cameras"] > 0.2
    assert "[cameras] warning: the poses explain" in log
    metrics = json.loads((tmp_path / "rot" / "metrics.json").read_text())
    assert metrics["cameras"]["track_support"]["cameras"] == support["cameras"]
