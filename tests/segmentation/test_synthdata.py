import numpy as np

from recon.types import Tracks
from segmentation.features import FeatureConfig
from segmentation.synthdata import (
    SynthDataConfig,
    degrade_depth,
    make_training_window,
    noisy_tracks,
    perturb_cameras,
    rotation_only,
)


def test_training_window_from_a_synthetic_clip():
    cfg = SynthDataConfig(computed_tracks_share=0.0, grid=(24, 14))
    w = make_training_window(3, cfg, FeatureConfig(), backbone=None)
    k = len(w.label)
    assert k > 100 and w.traj.shape == (k, 10, w.traj.shape[2]) and w.label.dtype == bool
    assert 0.0 < w.label.mean() < 1.0
    assert w.info["seed"] == 3 and w.info["tracks"] == "gt"
    again = make_training_window(3, cfg, FeatureConfig(), backbone=None)
    assert np.array_equal(w.traj, again.traj) and np.array_equal(
        w.label, again.label
    )  # deterministic


def test_noise_models(scene):
    tracks, cams, depth, dyn = scene()
    rng = np.random.default_rng(0)
    cfg = SynthDataConfig(
        bleed_share=1.0, texture_motion_share=1.0, jitter_px=(0.5, 0.5), dropout=(0.1, 0.1)
    )
    noisy = noisy_tracks(tracks, dyn, 5, rng, cfg, 1.0)
    assert noisy.xy.shape == tracks.xy.shape
    assert np.allclose(noisy.xy[5], tracks.xy[5])  # the reference frame is exact
    err = np.linalg.norm(noisy.xy - tracks.xy, axis=-1)[tracks.visible]
    assert 0.1 < np.median(err) < 3.0
    assert (
        np.array_equal(noisy.visible[5], tracks.visible[5])
        and noisy.visible.sum() < tracks.visible.sum()
    )

    pert = perturb_cameras(cams, rng, 0.5, 0.1)
    assert not np.allclose(pert.K, cams.K) and pert.info["perturbed"]
    rot = rotation_only(cams)
    assert np.allclose(rot.T_cam_world[:, :3, 3], 0) and np.allclose(
        rot.T_cam_world[:, :3, :3], cams.T_cam_world[:, :3, :3]
    )

    dyn_px = np.zeros(depth.depth.shape, bool)
    dyn_px[:, :20, :20] = True
    d = degrade_depth(depth.depth, dyn_px, rng)
    assert (
        d.depth.shape == depth.depth.shape
        and (d.confidence >= 0).all()
        and (d.confidence <= 1).all()
    )
    assert d.confidence[dyn_px].mean() < d.confidence[~dyn_px & (d.depth > 0)].mean()


def test_tracks_with_nan_outside_their_life_are_labelled():
    from segmentation.synthdata import _mask_labels

    xy = np.full((3, 2, 2), np.nan, np.float32)
    xy[:, 0] = [[1.5, 1.5]] * 3
    xy[1:, 1] = [[5.5, 5.5]] * 2
    vis = ~np.isnan(xy[..., 0])
    masks = np.zeros((3, 8, 8), bool)
    masks[:, 5, 5] = True
    lab = _mask_labels(Tracks(xy, vis), masks, np.arange(3))
    assert lab.tolist() == [False, True]
