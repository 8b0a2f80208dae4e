import numpy as np

from recon.synthetic.textures import _make_texture, _mirror, sample


def test_texture_lookup():
    assert np.allclose(_mirror(np.array([-1.0, 0.5, 11.0, 21.0]), 10.0), [1.0, 0.5, 9.0, 1.0])
    flat = _make_texture(np.full((32, 32, 3), 0.25, np.float32), "flat")
    out = sample(
        flat, np.array([0.0, 100.5, -7.0]), np.array([3.0, 40.0, 1e3]), np.array([0.0, 2.5, 9.0])
    )
    assert np.allclose(out, 0.25, atol=1e-5)
    ramp = np.repeat(np.linspace(0, 1, 64, dtype=np.float32)[None, :, None], 3, axis=2).repeat(
        64, axis=0
    )
    tex = _make_texture(np.ascontiguousarray(ramp), "ramp")
    a = sample(tex, np.array([10.5, 10.5 + 128.0]), np.array([5.0, 5.0]), np.zeros(2))
    assert np.allclose(a[0], a[1], atol=1e-5)  # mirrored repetition has period 2 * width
