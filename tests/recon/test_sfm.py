import dataclasses
import time

import numpy as np
import pytest

from recon.evaluate import camera_errors
from recon.sfm import (
    CameraConfig,
    estimate_cameras,
    register_backend,
)
from recon.types import Cameras, SparsePoints, Video
from tests.recon.panclip import pan_clip


def _video(n=4, h=32, w=48):
    return Video(np.zeros((n, h, w, 3), np.uint8), [f"{i}.png" for i in range(n)])


def test_bad_input_errors():
    v = _video()
    with pytest.raises(ValueError, match="masks .* must match frames"):
        estimate_cameras(v, masks=np.zeros((4, 10, 10), bool))
    with pytest.raises(ValueError, match="unknown \\['sift'\\]"):
        estimate_cameras(v, CameraConfig(paths=("sift",)))
    with pytest.raises(ValueError, match="backend 'nope' is not registered"):
        estimate_cameras(v, CameraConfig(backend="nope"))
    with pytest.raises(ValueError, match="at least 2 frames"):
        estimate_cameras(_video(1))


class _FixedBackend:
    def __init__(self, n_out=None, busy_s=0.0):
        self.n_out, self.busy_s = n_out, busy_s

    def estimate(self, video, cfg, *, masks, workdir, progress):
        t0 = time.process_time()
        while time.process_time() - t0 < self.busy_s:  # a backend that works for a while
            pass
        n = self.n_out or len(video)
        K = np.tile(np.array([[40.0, 0, 24], [0, 40, 16], [0, 0, 1]]), (n, 1, 1))
        return Cameras(
            K, np.tile(np.eye(4), (n, 1, 1)), video.width, video.height, [], {"path": "given"}
        ), SparsePoints.empty()


def test_pluggable_backend():
    register_backend("test-fixed", lambda: _FixedBackend(busy_s=0.05))
    cams, pts = estimate_cameras(_video(), CameraConfig(backend="test-fixed"))
    assert cams.names == ["0.png", "1.png", "2.png", "3.png"] and len(pts) == 0
    assert (
        cams.info["backend"] == "test-fixed"
        and cams.info["masks_used"] is False
        and cams.info["cpu_s"] >= 0.05  # the backend's work is counted
    )
    register_backend("test-short", lambda: _FixedBackend(n_out=2))
    with pytest.raises(RuntimeError, match="returned 2 cameras"):
        estimate_cameras(_video(), CameraConfig(backend="test-short"))


def _gt(Rs, K, w, h):
    n = len(Rs)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rs
    return Cameras(np.tile(K, (n, 1, 1)), T, w, h)


def test_pure_pan_gets_every_pose_right():
    frames, Rs, K, _ = pan_clip(n=10)
    v = Video(frames, [f"{i:05d}.png" for i in range(len(frames))])
    cams, pts = estimate_cameras(v, CameraConfig(num_threads=1, min_points=100))
    info = cams.info
    assert info["path"] in ("incremental", "fixed_focal", "global", "rotation_only")
    assert len(cams) == 10 and np.isfinite(cams.T_cam_world).all()
    assert info["attempts"] and "reason" in info
    err = camera_errors(cams, _gt(Rs, K, v.width, v.height))
    assert err["rot_err_deg_median"] <= 1.0
    assert err["focal_err_rel"] <= 0.05
    assert np.allclose(cams.T_cam_world[0], np.eye(4), atol=1e-9)  # world = first camera


def test_still_camera_takes_the_rotation_only_path():
    frames, _, _, _ = pan_clip(n=4, deg_per_frame=(0.0, 0.0, 0.0))
    v = Video(frames, [f"{i}.png" for i in range(4)])
    cams, pts = estimate_cameras(v, CameraConfig(num_threads=1))
    assert cams.info["path"] == "rotation_only" and "does not move" in cams.info["reason"]
    assert np.allclose(cams.T_cam_world[:, :3, :3], np.eye(3), atol=1e-3)
    assert cams.K[0, 0, 0] == pytest.approx(1.2 * v.width)  # focal not observable: the prior
    assert len(pts) > 0 and np.allclose(np.linalg.norm(pts.xyz, axis=1), 1.0)  # far shell
    assert cams.info["far_depth"] == 1.0  # tells the depth stage where the shell is


@pytest.mark.slow
def test_followed_subject_does_not_fool_the_cameras():
    # a textured subject fills the centre and stays put in the image while the camera pans
    frames, Rs, K, masks = pan_clip(n=10, subject_frac=0.6)
    v = Video(frames, [f"{i}.png" for i in range(10)])
    cams, _ = estimate_cameras(v, CameraConfig(num_threads=1, min_points=100))
    err = camera_errors(cams, _gt(Rs, K, v.width, v.height))
    assert err["rot_err_deg_median"] <= 1.0, cams.info["attempts"]
    assert "camera does not move" not in cams.info["reason"]


def test_a_followed_subject_does_not_make_the_tracks_path_take_a_pan_for_an_orbit():
    """A pan with a subject fixed in the image: a camera orbiting the subject explains all the
    tracks (0.99 against the rotation's 0.86), but on the border's tracks it explains no more
    than the rotation does, so the rotation-only model is taken."""
    from recon.tracks import compute_tracks

    frames, Rs, K, _ = pan_clip(n=6, subject_frac=0.3)
    v = Video(frames, [f"{i}.png" for i in range(6)])
    cams, _ = estimate_cameras(v, CameraConfig(num_threads=1), tracks=compute_tracks(frames))
    first = cams.info["attempts"][0]
    assert first["path"] == "tracks" and not first["passed"]
    sel = first["selection"]
    assert sel["region"] == "border"
    assert sel["poses_track_support"] < sel["rotation_track_support"] + 0.05
    assert cams.info["path"] == "rotation_only"
    assert camera_errors(cams, _gt(Rs, K, v.width, v.height))["rot_err_deg_median"] <= 0.5


def test_masks_reach_feature_extraction(tmp_path):
    import cv2

    frames, _, _, masks = pan_clip(n=4, subject_frac=0.5)
    v = Video(frames, [f"{i}.png" for i in range(4)])
    cfg = CameraConfig(num_threads=1, min_points=50, pan_min_inlier_frac=2.0)  # no pan shortcut
    cams, _ = estimate_cameras(v, cfg, masks=masks, workdir=tmp_path)
    assert cams.info["masks_used"] is True
    m = cv2.imread(str(tmp_path / "masks" / "00000.png.png"), cv2.IMREAD_GRAYSCALE)
    assert m.shape == masks[0].shape
    assert (m[masks[0]] == 0).all() and (m[~masks[0]] > 0).mean() > 0.9  # black = no features


@pytest.mark.slow
def test_camera_translation_synthetic_clip():
    """A translating (orbiting) camera around a textured scene with one moving object."""
    from recon.synthetic import make_clip

    clip = make_clip(
        1,
        camera_motion="orbit",
        num_frames=12,
        photo_prob=1.0,
        focal_range=(0.6, 1.0),
        object_size_range=(0.1, 0.3),
        num_objects=1,
        jitter_prob=0.0,
    )
    cams, pts = estimate_cameras(clip.video, CameraConfig(num_threads=1, min_points=300))
    assert cams.info["path"] != "rotation_only", cams.info["attempts"]
    assert len(cams) == 12 and len(pts) >= 300
    err = camera_errors(cams, clip.cameras)
    assert err["rot_err_deg_median"] <= 1.0, err
    assert err["focal_err_rel"] <= 0.05, err
    assert err["tdir_err_deg_median"] <= 5.0, err


def _orbit_clip(num_frames: int):
    """A photo-textured orbit with one moving object, at 240x144."""
    from recon.synthetic import make_clip

    return make_clip(
        1,
        camera_motion="orbit",
        num_frames=num_frames,
        photo_prob=1.0,
        focal_range=(0.6, 1.0),
        object_size_range=(0.1, 0.3),
        num_objects=1,
        jitter_prob=0.0,
        width=240,
        height=144,
    )


@pytest.mark.slow
def test_a_model_short_only_of_points_beats_the_rotation_only_fallback():
    """When every path fails, one that failed only the point count is used, not rotation-only."""
    clip = _orbit_clip(12)
    cfg = CameraConfig(
        num_threads=1, paths=("incremental", "rotation_only"), incremental_seeds=1, min_points=10**6
    )
    cams, _ = estimate_cameras(clip.video, cfg)
    assert cams.info["path"] == "incremental", cams.info["attempts"]
    assert "failed only the point count" in cams.info["reason"]
    assert cams.info["warnings"] and all(not a["passed"] for a in cams.info["attempts"])
    err = camera_errors(cams, clip.cameras)
    assert err["rot_err_deg_median"] <= 1.0 and err["tdir_err_deg_median"] <= 5.0, err
    # below the floor it is not used
    cams, _ = estimate_cameras(clip.video, dataclasses.replace(cfg, min_points_fallback=10**6))
    assert cams.info["path"] == "rotation_only"


@pytest.mark.slow
def test_dense_tracks_rescue_footage_with_too_few_sift_features():
    """With SIFT capped at 40 features a frame no SIFT path registers the clip; the same paths on
    the dense tracks (exact ones here) do, and recover the cameras."""
    from recon.types import Tracks

    clip = _orbit_clip(10)
    ys, xs = np.mgrid[1:144:3, 1:240:3]
    queries = np.concatenate(
        [np.stack([np.full(xs.size, f), xs.ravel() + 0.5, ys.ravel() + 0.5], 1) for f in (0, 5, 9)]
    )
    tracks, _ = clip.gt_tracks(queries.astype(float))
    cfg = CameraConfig(
        num_threads=1,
        max_features=40,
        sift_low_peak_threshold=0.0067,
        incremental_seeds=1,
        paths=("incremental", "rotation_only"),
        min_points=300,
        track_keypoints=1500,
    )
    cams, _ = estimate_cameras(clip.video, cfg, tracks=Tracks(tracks.xy, tracks.visible))
    assert cams.info["path"] == "tracks_fixed_focal", cams.info["attempts"]
    assert (
        cams.info["attempts"][0]["path"] == "incremental" and not cams.info["attempts"][0]["passed"]
    )
    assert cams.info["track_keypoints"]["tracks"] == 1500
    support = cams.info["attempts"][-1]["track_support"]
    assert support["fundamental"] - support["cameras"] <= cfg.track_path_max_gap
    err = camera_errors(cams, clip.cameras)
    assert err["rot_err_deg_median"] <= 1.0 and err["tdir_err_deg_median"] <= 5.0, err
    # without tracks, or when the model must explain more of the tracks than fitted fundamental
    # matrices do, the fallback is taken
    cams, _ = estimate_cameras(clip.video, cfg)
    assert cams.info["path"] == "rotation_only"
    strict = dataclasses.replace(cfg, track_path_max_gap=-1.0)
    cams, _ = estimate_cameras(clip.video, strict, tracks=Tracks(tracks.xy, tracks.visible))
    assert cams.info["path"] == "rotation_only"
    assert any("fundamental" in r for a in cams.info["attempts"] for r in a["reasons"])
    with pytest.raises(ValueError, match="track_paths: unknown"):
        estimate_cameras(clip.video, dataclasses.replace(cfg, track_paths=("rotation_only",)))


@pytest.mark.slow
def test_the_tracks_path_comes_first_and_keeps_its_checks(tmp_path):
    """Given the dense tracks, the default paths start with the tracks path (GRIC, focal length
    from the fundamental matrices, incremental poses in rounds), whose model must pass the same
    checks as the others; cameras.json records what it did."""
    import json

    from recon.types import Tracks

    clip = _orbit_clip(10)
    ys, xs = np.mgrid[1:144:4, 1:240:4]
    queries = np.concatenate(
        [np.stack([np.full(xs.size, f), xs.ravel() + 0.5, ys.ravel() + 0.5], 1) for f in (0, 5, 9)]
    )
    tracks, _ = clip.gt_tracks(queries.astype(float))
    tracks = Tracks(tracks.xy, tracks.visible)
    cfg = CameraConfig(num_threads=1, min_points=300)
    cams, pts = estimate_cameras(clip.video, cfg, tracks=tracks)
    assert cams.info["path"] == "tracks", cams.info["attempts"]
    first = cams.info["attempts"][0]
    assert first["path"] == "tracks" and first["passed"]
    assert first["track_sfm"]["motion_model"]["general"]
    err = camera_errors(cams, clip.cameras)
    assert err["rot_err_deg_median"] <= 0.3 and err["focal_err_rel"] <= 0.05, err
    assert len(pts) >= 300 and pts.obs_frame is not None
    cams.save(tmp_path / "cameras.json")
    assert json.loads((tmp_path / "cameras.json").read_text())["info"]["path"] == "tracks"
    # a model that fails a check is not used: the cascade after it runs as before
    strict = dataclasses.replace(cfg, max_reproj_px=1e-6, paths=("tracks", "rotation_only"))
    cams, _ = estimate_cameras(clip.video, strict, tracks=tracks)
    assert cams.info["path"] == "rotation_only"
    assert not cams.info["attempts"][0]["passed"]


def test_colmap_then_opencv_png_import_order():
    """pycolmap loaded before OpenCV breaks cv2's PNG writer; our modules load OpenCV first."""
    import subprocess
    import sys

    code = (
        "import recon.colmap_io, recon.sfm, pycolmap, cv2, numpy as np\n"
        "ok, buf = cv2.imencode('.png', np.zeros((8, 8, 3), np.uint8)); assert ok\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="."
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-500:]


def test_result_saves_as_cameras_json_and_colmap_text(tmp_path):
    from recon.colmap_io import read_colmap, write_colmap_text

    frames, _, _, _ = pan_clip(n=5)
    v = Video(frames, [f"{i:05d}.png" for i in range(5)])
    cams, pts = estimate_cameras(v, CameraConfig(num_threads=1, min_points=50))
    cams.save(tmp_path / "cameras.json")
    back = Cameras.load(tmp_path / "cameras.json")
    assert (
        np.allclose(back.T_cam_world, cams.T_cam_world) and back.info["path"] == cams.info["path"]
    )
    write_colmap_text(tmp_path / "colmap/sparse/0", cams, pts)
    cams2, pts2 = read_colmap(tmp_path / "colmap/sparse/0")
    assert np.allclose(cams2.T_cam_world, cams.T_cam_world, atol=1e-9) and len(pts2) == len(pts)
