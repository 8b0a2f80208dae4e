"""End-to-end runs of the pipeline on tiny synthetic scenes (a few seconds each)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import stillsplat.pipeline as pipeline_module
from common.config import load_config
from recon.synthetic import SyntheticConfig, make_clip, write_clip
from recon.types import Cameras
from segmentation.metrics import sequence_metrics
from splatting.gaussians import load_ply
from stillsplat.pipeline import PipelineConfig, PipelineError, border_share, run_pipeline

REPO = Path(__file__).resolve().parents[2]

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


@pytest.mark.slow
def test_pipeline_outputs_on_a_tiny_clip(tmp_path, capsys):
    scene = tiny_clip(tmp_path, num_objects=1, camera_motion="sideways")
    metrics = run_pipeline(scene, tmp_path / "out", tiny_cfg(), quiet=True)
    assert "[masks] warning" not in capsys.readouterr().err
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
    assert 0 < metrics["ssim_static_vs_input"] <= 1
    assert "at_working_size" not in metrics  # trained at the working size


@pytest.mark.slow
def test_a_model_trained_smaller_is_also_scored_at_the_working_size(tmp_path):
    scene = tiny_clip(tmp_path, num_objects=1)
    metrics = run_pipeline(scene, tmp_path / "out", tiny_cfg("splat.width=64"), quiet=True)
    renders = cv2.imread(str(tmp_path / "out" / "renders" / "00000.png"))
    assert renders.shape[:2] == (36, 64)
    at = metrics["at_working_size"]
    assert at["size"] == [128, 72]
    assert np.isfinite(at["psnr_static_vs_input"]) and 0 < at["ssim_static_vs_input"] <= 1
    assert at["psnr_static_vs_input"] != metrics["psnr_static_vs_input"]


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_loading_notes_and_a_long_clip_hint_are_printed(tmp_path, capsys, monkeypatch):
    import stillsplat.pipeline as pipeline_module

    scene = tiny_clip(tmp_path, seed=3, num_frames=5)
    (scene / "images" / "notes.txt").write_text("not a frame")
    monkeypatch.setattr(pipeline_module, "LONG_CLIP_FRAMES", 4)
    pipe = pipeline_module.Pipeline(scene, tmp_path / "out", tiny_cfg())
    pipe.out.mkdir()
    assert len(pipe.stage_frames(pipe._load_scene())) == 5
    log = capsys.readouterr().out
    assert "[frames] ignored 1 non-image file(s)" in log and "notes.txt" in log
    assert "[frames] 5 frames:" in log and "scene.stride" in log
    quiet = pipeline_module.Pipeline(scene, tmp_path / "out2", tiny_cfg(), quiet=True)
    quiet.out.mkdir()
    quiet.stage_frames(quiet._load_scene())
    assert capsys.readouterr().out == ""


@pytest.mark.slow
def test_masks_none_and_gt_need_gt(tmp_path):
    scene = tiny_clip(tmp_path, seed=2, num_objects=1)
    (scene / "masks").rename(scene / "elsewhere")
    with pytest.raises(PipelineError, match="ground-truth masks"):
        run_pipeline(scene, tmp_path / "gt", tiny_cfg("masks=gt"), quiet=True)
    run_pipeline(scene, tmp_path / "none", tiny_cfg("masks=none"), quiet=True)
    masks = np.load(tmp_path / "none" / "masks.npz")["final"]
    assert not masks.any()


@pytest.mark.slow
def test_static_camera_clip(tmp_path):
    scene = tiny_clip(tmp_path, seed=3, camera_motion="static", num_objects=1)
    run_pipeline(scene, tmp_path / "out", tiny_cfg(), quiet=True)
    check_outputs(tmp_path / "out", 6)
    cams = Cameras.load(tmp_path / "out" / "cameras.json")
    centres = np.stack([np.linalg.inv(T)[:3, 3] for T in cams.T_cam_world])
    assert cams.info["path"] == "rotation_only" and np.ptp(centres, axis=0).max() < 1e-6


@pytest.mark.slow
def test_frame_filling_object(tmp_path):
    # a box close to the camera: more than half of every frame is the moving object
    scene = tiny_clip(
        tmp_path, seed=10, num_objects=1, object_size_range=(0.9, 0.9), object_kinds=("box",)
    )
    shares = [cv2.imread(str(p), 0).mean() / 255 for p in sorted((scene / "masks").iterdir())]
    assert min(shares) > 0.5, shares
    run_pipeline(scene, tmp_path / "out", tiny_cfg(), quiet=True)
    check_outputs(tmp_path / "out", 6)


@pytest.mark.slow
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
    loud = [c for c in cmd if c != "--quiet"]
    res = subprocess.run(loud, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "[splat] resuming the interrupted training from" in res.stdout
    assert "[splat] the training went on from step" in res.stdout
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


@pytest.mark.slow
def test_pose_refinement_with_a_frame_stride_and_no_stale_refined_poses(tmp_path):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    out = tmp_path / "out"
    cfg = tiny_cfg("masks=gt", "splat.frame_stride=2", "splat.train.pose_refine=true")
    run_pipeline(scene, out, cfg, quiet=True)  # trains on every other frame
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


@pytest.mark.slow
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


def test_approximate_cameras_are_estimated_again_without_what_moves(tmp_path, capsys, monkeypatch):
    real = pipeline_module.estimate_cameras
    calls = []
    second_passes = [True]

    def spy(video, cfg, *, masks=None, **kw):
        calls.append(masks)
        cams, pts = real(video, cfg, masks=masks, **kw)
        # the first estimate as when no path passes its checks, the second as it passes them
        cams.info["reliable"] = masks is not None and second_passes[0]
        return cams, pts

    monkeypatch.setattr(pipeline_module, "estimate_cameras", spy)
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    out = tmp_path / "out"
    run_pipeline(scene, out, tiny_cfg(), quiet=True)
    # the second estimate is given the masks that the masks stage makes on the first one
    assert len(calls) == 2 and calls[0] is None
    assert calls[1].shape == (6, 72, 128) and calls[1].dtype == bool
    record = Cameras.load(out / "cameras.json").info["masks_pass"]
    assert record["accepted"] and record["dynamic_frac"] == round(float(calls[1].mean()), 4)
    assert Cameras.load(out / "cache" / "cameras_first" / "cameras.json").info["reliable"] is False
    # a rerun reuses both; another masks setting estimates the second one again, not the first
    run_pipeline(scene, out, tiny_cfg())
    assert len(calls) == 2 and "[cameras] reusing" in capsys.readouterr().out
    run_pipeline(scene, out, tiny_cfg("segmentation.threshold=0.6"), quiet=True)
    assert len(calls) == 3 and calls[2] is not None
    # a second estimate that fails its checks as well leaves the first one
    second_passes[0] = False
    run_pipeline(scene, out, tiny_cfg("segmentation.threshold=0.7"), quiet=True)
    kept = Cameras.load(out / "cameras.json")
    first = Cameras.load(out / "cache" / "cameras_first" / "cameras.json")
    assert len(calls) == 4 and not kept.info["masks_pass"]["accepted"]
    np.testing.assert_array_equal(kept.T_cam_world, first.T_cam_world)
    # without the second estimate, or with reliable first cameras, the masks settings do not
    # reach the cameras
    monkeypatch.setattr(pipeline_module, "estimate_cameras", real)
    run_pipeline(scene, tmp_path / "plain", tiny_cfg("cameras.masks_pass=false"), quiet=True)
    assert "masks_pass" not in Cameras.load(tmp_path / "plain" / "cameras.json").info
    assert not (tmp_path / "plain" / "cache" / "cameras_first").exists()


@pytest.mark.slow
def test_cameras_that_leave_out_the_parallax_are_reported(tmp_path, capsys):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1, camera_motion="sideways", num_frames=12)
    # a rotation-only model of a camera that moves sideways explains little of the tracked motion
    run_pipeline(scene, tmp_path / "rot", tiny_cfg("masks=gt", "cameras.paths=[rotation_only]"))
    log = capsys.readouterr().err  # a warning: on stderr
    support = Cameras.load(tmp_path / "rot" / "cameras.json").info["track_support"]
    assert support["fundamental"] - support["cameras"] > 0.2
    assert "[cameras] warning: the poses explain" in log
    metrics = json.loads((tmp_path / "rot" / "metrics.json").read_text())
    assert metrics["cameras"]["track_support"]["cameras"] == support["cameras"]


# ---------------------------------------------------------------------------------------------
# reliability: nothing outside OUT, errors in words, checks before writes, reuse of intact stages


def _cli(scene, out, *sets, quiet=True):
    cmd = [sys.executable, str(REPO / "apps" / "reconstruct.py"), str(scene), "--out", str(out)]
    cmd += ["--config", str(REPO / "configs" / "fast.yaml")] + (["--quiet"] if quiet else [])
    for s in [*TINY, *sets]:
        cmd += ["--set", s]
    return cmd


@pytest.mark.slow
def test_a_run_leaves_nothing_in_the_system_temp_folder(tmp_path):
    """A kill in the cameras stage, then a run to the end: the system temp folder (TMPDIR) stays
    empty, COLMAP's scratch folder lives in OUT/cache and goes with the next run."""
    scene = tiny_clip(tmp_path, seed=2, num_objects=1, num_frames=8)
    out, systmp = tmp_path / "out", tmp_path / "systmp"
    systmp.mkdir()
    env = dict(
        os.environ, PYTHONPATH=str(REPO), TMPDIR=str(systmp), XDG_CACHE_HOME=str(tmp_path / "c")
    )
    env.pop("TORCHINDUCTOR_CACHE_DIR", None)
    proc = subprocess.Popen(_cli(scene, out), env=env)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if list(systmp.rglob("database.db")) or list(out.rglob("database.db")):
            break  # COLMAP is at work: the cameras stage
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before the cameras stage could be interrupted"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not list(systmp.iterdir()), list(systmp.iterdir())
    assert list((out / "cache").glob(".sfm.*.tmp"))  # the scratch folder the kill left
    res = subprocess.run(_cli(scene, out), env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert not list(systmp.iterdir()), list(systmp.iterdir())
    assert not list(out.rglob(".*.tmp")) and (out / "gaussians.ply").is_file()


def test_the_scene_and_the_options_are_checked_before_anything_is_written(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no image frames"):
        run_pipeline(empty, tmp_path / "out1", tiny_cfg(), quiet=True)
    assert not (tmp_path / "out1").exists()
    scene = tiny_clip(tmp_path, seed=0, num_objects=1)
    shutil.rmtree(scene / "masks")
    with pytest.raises(PipelineError, match="--masks gt needs ground-truth masks"):
        run_pipeline(scene, tmp_path / "out2", tiny_cfg("masks=gt"), quiet=True)
    assert not (tmp_path / "out2").exists()


def test_an_output_folder_that_cannot_be_written_is_named(tmp_path, monkeypatch):
    scene = tiny_clip(tmp_path, seed=0, num_objects=1)
    a_file = tmp_path / "out.txt"
    a_file.write_text("not a folder")
    with pytest.raises(PipelineError, match="out.txt is a file: give --out a folder"):
        run_pipeline(scene, a_file, tiny_cfg(), quiet=True)
    with pytest.raises(PipelineError, match="a file stands where a folder is needed"):
        run_pipeline(scene, a_file / "sub", tiny_cfg(), quiet=True)

    def refuse(*args, **kwargs):  # a read-only folder (as root, chmod would not stop the write)
        raise PermissionError(13, "Permission denied", str(kwargs.get("dir", "?")))

    monkeypatch.setattr(pipeline_module.tempfile, "mkstemp", refuse)
    with pytest.raises(PipelineError) as e:
        run_pipeline(scene, tmp_path / "ro", tiny_cfg(), quiet=True)
    message = str(e.value)
    assert "cannot write the output folder" in message and "permission denied" in message
    assert "[Errno" not in message and "choose another --out" in message


def test_the_command_line_says_what_is_wrong_with_the_output_folder(tmp_path):
    scene = tiny_clip(tmp_path, seed=0, num_objects=1)
    a_file = tmp_path / "out.txt"
    a_file.write_text("x")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for out in (a_file, a_file / "sub"):
        res = subprocess.run(_cli(scene, out), env=env, capture_output=True, text=True)
        assert res.returncode == 1 and res.stderr.startswith("error: "), res.stderr
        assert "Traceback" not in res.stderr and "[Errno" not in res.stderr, res.stderr
        assert str(a_file) in res.stderr


@pytest.mark.slow
def test_a_damaged_output_of_a_finished_stage_is_recomputed(tmp_path, capsys):
    scene = tiny_clip(tmp_path, seed=1, num_objects=1)
    out = tmp_path / "out"
    run_pipeline(scene, out, tiny_cfg("masks=gt"), quiet=True)
    ply = out / "gaussians.ply"
    whole = ply.read_bytes()
    ply.write_bytes(whole[: len(whole) // 2])  # a write cut off half way (a full disk, a copy)
    run_pipeline(scene, out, tiny_cfg("masks=gt"))
    captured = capsys.readouterr()
    assert "[splat] warning: the finished stage's outputs do not match" in captured.err
    assert "gaussians.ply has" in captured.err and "[splat] running" in captured.out
    assert "[cameras] reusing" in captured.out
    assert ply.read_bytes() == whole  # recomputed, the same model
    assert load_ply(ply)["means"].shape[0] > 0


@pytest.mark.slow
def test_a_still_camera_and_a_reused_warning_are_reported(tmp_path, capsys):
    scene = tiny_clip(tmp_path, seed=3, camera_motion="static", num_objects=1)
    run_pipeline(scene, tmp_path / "out", tiny_cfg("masks=gt"))
    assert "[cameras] the camera does not move" in capsys.readouterr().out
    # a rotation-only model of a camera that moves sideways: warned again when reused
    scene = tiny_clip(tmp_path, seed=1, num_objects=1, camera_motion="sideways", num_frames=12)
    cfg = tiny_cfg("masks=gt", "cameras.paths=[rotation_only]")
    run_pipeline(scene, tmp_path / "rot", cfg, quiet=True)
    assert "[cameras] warning: the poses explain" in capsys.readouterr().err
    run_pipeline(scene, tmp_path / "rot", cfg, quiet=True)  # every stage reused, quietly
    assert "[cameras] warning: the poses explain" in capsys.readouterr().err


def _frame_filling_rectangle_clip(folder: Path, frames: int = 10) -> Path:
    """A photo (the moving object) over 83% of every frame, sliding 1 px a frame across another
    (the static background, seen only around it)."""
    from skimage import data

    w, h = 160, 96
    background = cv2.resize(data.astronaut(), (w, h))
    photo = cv2.resize(data.coffee(), (148, 86))
    (folder / "images").mkdir(parents=True)
    for t in range(frames):
        frame = background.copy()
        frame[5:91, 2 + t : 150 + t] = photo
        cv2.imwrite(str(folder / "images" / f"{t:05d}.png"), frame[..., ::-1])
    return folder


@pytest.mark.slow
def test_a_moving_object_that_fills_the_frame_is_warned_about(tmp_path, capsys):
    scene = _frame_filling_rectangle_clip(tmp_path / "rect")
    # the mask head drops the thin ring of background around the photo from the final masks (it
    # is not an object); the warning looks at what moves against the cameras
    sets = ["scene.width=160", "splat.width=160", "splat.train.iterations=20"]
    run_pipeline(scene, tmp_path / "out", tiny_cfg(*sets), quiet=True)
    err = capsys.readouterr().err
    assert "[masks] warning: the masks cover" in err and "fills most of the frame" in err
    # repeated when the masks are reused
    run_pipeline(scene, tmp_path / "out", tiny_cfg(*sets), quiet=True)
    assert "fills most of the frame" in capsys.readouterr().err


def test_border_share_of_masks():
    masks = np.zeros((2, 40, 100), bool)
    masks[:, 10:30, 30:70] = True  # an object inside the frame
    border, whole = border_share(masks)
    assert border == 0.0 and whole == pytest.approx(0.2)
    ring = np.ones((2, 40, 100), bool)
    ring[:, 5:35, 5:95] = False  # what surrounds a frame-filling object
    border, whole = border_share(ring)
    assert border == 1.0 and whole == pytest.approx(1 - 30 * 90 / 4000)
