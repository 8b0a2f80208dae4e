import numpy as np
import pytest

from recon.types import Tracks
from segmentation.features import (
    CH,
    CHANNEL_GROUPS,
    CHANNELS,
    FeatureConfig,
    video_features,
    window_features,
    window_starts,
)


def test_window_starts_cover_the_clip():
    assert window_starts(5, 10, 5) == [0]
    assert window_starts(10, 10, 5) == [0]
    assert window_starts(23, 10, 5) == [0, 5, 10, 13]
    for n in (11, 37, 50):
        starts = window_starts(n, 10, 5)
        covered = np.zeros(n, bool)
        for s in starts:
            covered[s : s + 10] = True
        assert covered.all() and starts[-1] + 10 == n


def test_shapes_and_channel_groups(scene):
    tracks, cams, depth, dyn = scene()
    sem_maps = np.random.default_rng(0).normal(size=(10, 20, 30, 40)).astype(np.float32)
    wf = window_features(tracks, cams, depth, sem_maps, 0, FeatureConfig(sem_components=8))
    k = len(wf)
    assert wf.traj.shape == (k, 10, len(CHANNELS)) and wf.traj.dtype == np.float32
    assert wf.visible.shape == (k, 10) and wf.xy.shape == (k, 10, 2)
    assert wf.sem.shape == (k, 8)
    assert np.isfinite(wf.traj).all() and np.isfinite(wf.sem).all()
    assert wf.visible[:, wf.ref].all()  # every track of a window is visible in its reference frame
    # whitened semantic components: zero mean, unit variance over the window's tracks
    assert np.allclose(wf.sem.mean(0), 0, atol=1e-4) and np.allclose(wf.sem.std(0), 1, atol=1e-3)
    grouped = {c for g in CHANNEL_GROUPS.values() for c in g}
    assert grouped == set(CHANNELS)
    wins = video_features(tracks, cams, depth, None, FeatureConfig(window=6, stride=3))
    assert [w.frames[0] for w in wins] == [0, 3, 4]
    assert all(w.sem.shape[1] == 16 and not w.sem.any() for w in wins)


@pytest.mark.parametrize("translate", [True, False])
def test_static_residuals_small_dynamic_large(scene, translate):
    tracks, cams, depth, dyn = scene(translate=translate)
    wf = window_features(tracks, cams, depth, None, 0)
    d = dyn[wf.track_ids]
    vis = wf.visible.copy()
    vis[:, wf.ref] = False

    def mean(name, sel):
        return float(wf.traj[sel][..., CH[name]][vis[sel]].mean())

    for name in ("res_tri", "res_dep"):
        assert mean(name, ~d) < 0.5 < 2.0 < mean(name, d), name
    if translate:  # the epipolar constraint only exists with a baseline
        assert mean("res_samp", ~d) < 0.1 < 1.0 < mean("res_samp", d)
    else:  # a rotating camera: the homography explains the static scene exactly
        assert mean("res_href", ~d) < 0.1 < 2.0 < mean("res_href", d)
        assert mean("res_samp", ~d) == 0.0  # no baseline: no Sampson error is given
        assert float(np.abs(wf.traj[..., CH["base_ref"]]).max()) == 0.0


def _compare(a, b, atol):
    assert np.array_equal(a.track_ids, b.track_ids)
    diff = np.abs(a.traj - b.traj).max(axis=(0, 1))
    bad = {CHANNELS[i]: float(diff[i]) for i in np.flatnonzero(diff > atol)}
    assert not bad, bad


def test_features_do_not_depend_on_scene_scale(scene):
    a = window_features(*scene(world_scale=1.0)[:3], None, 0)
    b = window_features(*scene(world_scale=3.7)[:3], None, 0)
    _compare(a, b, atol=1e-3)


def test_features_do_not_depend_on_image_size(scene):
    a = window_features(*scene(image_scale=1.0)[:3], None, 0)
    b = window_features(*scene(image_scale=2.0)[:3], None, 0)
    assert np.array_equal(a.track_ids, b.track_ids)
    diff = np.abs(a.traj - b.traj)
    depth_based = [
        CH[c] for c in ("logd", "dlogd", "res_dep", "res_dep_rel", "dep_incons", "base_ref")
    ]
    other = [i for i in range(len(CHANNELS)) if i not in depth_based]
    # channels that do not use the depth maps agree exactly
    assert diff[..., other].max() < 1e-3, {CHANNELS[i]: float(diff[..., i].max()) for i in other}
    # the test scene paints depth in squares, which differ by a pixel at their edges between sizes
    assert np.median(diff[..., depth_based]) < 1e-2
    assert np.mean(diff[..., depth_based] > 0.05) < 0.1


def test_works_without_depth_and_rejects_bad_input(scene):
    tracks, cams, depth, dyn = scene()
    wf = window_features(tracks, cams, None, None, 0)
    assert not wf.traj[..., CH["has_depth"]].any() and not wf.traj[..., CH["res_dep"]].any()
    assert wf.traj[..., CH["res_tri"]].any()
    with pytest.raises(ValueError, match="cameras"):
        window_features(Tracks(tracks.xy[:5], tracks.visible[:5]), cams, depth, None, 0)
    with pytest.raises(ValueError, match="Tracks.xy"):
        window_features(Tracks(tracks.xy[..., :1], tracks.visible), cams, depth, None, 0)
    with pytest.raises(ValueError, match="semantic"):
        window_features(tracks, cams, depth, np.zeros((3, 4, 5, 6), np.float32), 0)


def test_dense_tracks_are_thinned_evenly(scene):
    tracks, cams, depth, dyn = scene(n_static=3000)
    wf = window_features(tracks, cams, depth, None, 0, FeatureConfig(max_tracks=400))
    assert 250 < len(wf) <= 400
    # the kept tracks cover the frame: every quadrant holds a fair share
    p = wf.xy[:, wf.ref]
    quads = [
        (p[:, 0] < cams.width / 2) & (p[:, 1] < cams.height / 2),
        (p[:, 0] >= cams.width / 2) & (p[:, 1] >= cams.height / 2),
    ]
    assert all(q.sum() > 0.1 * len(wf) for q in quads)
