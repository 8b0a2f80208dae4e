import numpy as np

from recon.synthetic import make_clip
from recon.synthetic.evaluate import synthetic_depth_errors, synthetic_track_errors
from recon.types import Depth, Tracks

SMALL = dict(width=160, height=96, num_frames=6)


def test_error_helpers_on_ground_truth():
    clip = make_clip(10, **SMALL)
    exact = Tracks(clip.tracks.xy, clip.tracks.visible.copy())
    m = synthetic_track_errors(clip, exact)
    assert m["epe_median"] < 1e-3 and m["coverage"] == 1.0
    d = synthetic_depth_errors(clip, Depth(clip.depth * 2.0, np.ones_like(clip.depth)))
    assert d["abs_rel"] < 1e-6 and d["confident_fraction"] == 1.0
