import numpy as np

from recon.projection import backproject, project


def test_backproject_pixel_centre():
    K = np.array([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    depth = np.full((10, 10), 2.0)
    p = backproject(depth, K, np.eye(4), np.array([4]), np.array([4]))  # centre at (4.5, 4.5)
    assert np.allclose(p, [[(4.5 - 5) / 10 * 2, (4.5 - 5) / 10 * 2, 2.0]])


def test_project_inverts_backproject_and_flags_points_outside():
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.5]
    depth = np.full((12, 16), 3.0)
    us, vs = np.array([0, 7, 15]), np.array([0, 5, 11])
    X = backproject(depth, K, T, us, vs)
    behind = np.array([[0.0, 0.0, -5.0]])
    pc, xn, yn, u, v, inside = project(np.concatenate([X, behind]), K, T, 16, 12)
    assert np.array_equal(u[:3], us) and np.array_equal(v[:3], vs)
    assert np.allclose(pc[:3, 2], 3.0)
    assert inside.tolist() == [True, True, True, False]
