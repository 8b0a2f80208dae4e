import numpy as np

from recon.synthetic.raycast import BOX, ELLIPSOID, Primitive, cast, intersect


def test_ray_casting_primitives():
    # unit sphere at z = 5 seen from the origin: the centre ray hits at depth 4
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.1, 1.0], [0.0, 1.0, 1.0]])
    o = np.array([0.0, 0.0, -5.0])
    t = intersect(ELLIPSOID, False, o, (d[:, 0], d[:, 1], d[:, 2]), 1e-3)
    assert np.isclose(t[0], 4.0) and np.isfinite(t[1]) and np.isinf(t[2])
    tb = intersect(BOX, False, o, (d[:, 0], d[:, 1], d[:, 2]), 1e-3)
    assert np.isclose(tb[0], 4.0) and np.isclose(tb[1], 4.0) and np.isinf(tb[2])
    # from inside a box, every ray hits its far side
    inside = intersect(BOX, True, np.zeros(3), (d[:, 0], d[:, 1], d[:, 2]), 1e-3)
    assert np.allclose(inside, [1.0, 1.0, 1.0])
    # the nearest of two primitives wins
    far = Primitive(BOX, lambda t: (np.eye(3), np.array([0, 0, 10.0])), (), np.ones(3))
    near = Primitive(ELLIPSOID, lambda t: (np.eye(3), np.array([0, 0, 5.0])), (), np.ones(3))
    depth, index = cast([far, near], 0.0, np.zeros(3), d[:1])
    assert index[0] == 1 and np.isclose(depth[0], 4.0)
