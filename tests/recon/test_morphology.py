import numpy as np

from recon.morphology import dilate_masks


def test_dilate_masks_grows_by_a_disc_or_a_square():
    m = np.zeros((2, 11, 11), bool)
    m[0, 5, 5] = True
    disc = dilate_masks(m, 2)
    square = dilate_masks(m, 2, "square")
    assert disc.dtype == bool and disc.shape == m.shape
    assert square[0, 3:8, 3:8].all() and square[0].sum() == 25  # the 5x5 square
    assert disc[0, 5, 3:8].all() and disc[0, 3:8, 5].all() and not disc[0, 3, 3]  # no corners
    assert not disc[1].any() and not square[1].any()
    # one frame at a time, and no growth at 0 px (a copy)
    assert np.array_equal(dilate_masks(m[0], 2), disc[0])
    same = dilate_masks(m, 0)
    assert np.array_equal(same, m) and same is not m
