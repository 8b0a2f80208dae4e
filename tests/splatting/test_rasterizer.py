import math

import pytest
import torch

from splatting.rasterizer import RasterSettings, bench_scene, project_gaussians, rasterize
from splatting.reference import rasterize_dense

TENSORS = ("means", "quats", "scales", "opacities", "colors", "staticness", "T_cam_world", "K")


def random_scene(
    n=60,
    width=37,
    height=29,
    dtype=torch.float32,
    seed=0,
    opacity=(0.05, 0.95),
    spread=1.0,
    device="cpu",
):
    """Gaussians in front of a slightly rotated, translated camera; many cross tile borders."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    means = (
        torch.randn(n, 3, generator=g, dtype=f64)
        * torch.tensor([1.0, 0.7, 0.8], dtype=f64)
        * spread
    )
    means = means + torch.tensor([0.0, 0.0, 4.0], dtype=f64)
    lo, hi = opacity
    ang = 0.1
    T = torch.eye(4, dtype=f64)
    T[:3, :3] = torch.tensor(
        [[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]],
        dtype=f64,
    )
    T[:3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=f64)
    scene = dict(
        means=means,
        quats=torch.randn(n, 4, generator=g, dtype=f64),
        scales=torch.exp(torch.randn(n, 3, generator=g, dtype=f64) * 0.5 - 2.3),
        opacities=lo + (hi - lo) * torch.rand(n, generator=g, dtype=f64),
        colors=torch.rand(n, 3, generator=g, dtype=f64),
        staticness=torch.rand(n, generator=g, dtype=f64),
        T_cam_world=T,
        K=torch.tensor(
            [[30.0, 0, width / 2 + 0.3], [0, 31.0, height / 2 - 0.2], [0, 0, 1]], dtype=f64
        ),
    )
    scene = {k: v.to(device, dtype) for k, v in scene.items()}
    scene.update(width=width, height=height)
    return scene


def with_grad(scene):
    return {k: (v.clone().requires_grad_(True) if k in TENSORS else v) for k, v in scene.items()}


def loss_of(color, alpha, depth_accum, target):
    return ((color - target) ** 2).sum() + 0.3 * (alpha**2).sum() + 0.01 * depth_accum.sum()


def compare(scene, settings=RasterSettings(), background=None, grad_tol=1e-3, fwd_tol=1e-4):
    dtype, device = scene["means"].dtype, scene["means"].device
    bg = (
        torch.tensor([0.2, 0.5, 0.9], dtype=dtype, device=device)
        if background is None
        else background
    )
    fast_in, ref_in = with_grad(scene), with_grad(scene)
    out = rasterize(**fast_in, background=bg, settings=settings)
    ref = rasterize_dense(**ref_in, background=bg)
    for key in ("color", "alpha", "depth_accum"):
        err = (getattr(out, key) - ref[key]).abs().max().item()
        assert err <= fwd_tol, f"{key}: max abs error {err}"
    target = torch.rand_like(out.color)
    loss_of(out.color, out.alpha, out.depth_accum, target).backward()
    loss_of(ref["color"], ref["alpha"], ref["depth_accum"], target).backward()
    for k in TENSORS:
        a, b = fast_in[k].grad, ref_in[k].grad
        rel = ((a - b).norm() / b.norm().clamp_min(1e-12)).item()
        assert rel <= grad_tol, f"grad {k}: relative error {rel}"
    return out, ref


@pytest.mark.parametrize("tile", [(8, 8), (4, 4), (16, 16), (5, 3)])
def test_matches_dense_reference_float32(tile, device):
    out, ref = compare(
        random_scene(seed=1, device=device),
        RasterSettings(tile_width=tile[0], tile_height=tile[1]),
    )
    assert out.color.device.type == device.type
    assert ref["alpha"].max() > 0.5  # the scene actually overlaps


def test_matches_reference_with_clamped_alpha_and_early_stop(device):
    # opaque, heavily overlapping Gaussians: alpha' hits the 0.99 clamp and T drops below 1e-4
    scene = random_scene(n=80, seed=2, opacity=(0.9, 1.0), spread=0.4, device=device)
    scene["scales"] = scene["scales"] * 3
    g = torch.Generator().manual_seed(0)
    scene["staticness"] = (0.7 + 0.3 * torch.rand(80, generator=g)).to(device)
    out, ref = compare(scene)
    assert (ref["alpha"] > 1 - 1e-3).float().mean() > 0.1  # early stop reached on many pixels
    assert (scene["opacities"] > 0.99).any()  # and some alpha' are clamped


def test_matches_reference_float64_exactly(device):
    scene = random_scene(dtype=torch.float64, seed=3, device=device)
    compare(scene, fwd_tol=1e-10, grad_tol=1e-9)


def test_gradcheck_float64(device):
    scene = random_scene(
        n=5, width=12, height=10, dtype=torch.float64, seed=4, spread=0.3, device=device
    )
    scene["scales"] = scene["scales"] * 2
    names = list(TENSORS)

    def fn(*tensors):
        out = rasterize(
            **dict(zip(names, tensors)),
            width=12,
            height=10,
            background=torch.full((3,), 0.3, dtype=torch.float64, device=device),
        )
        return out.color, out.alpha, out.depth

    inputs = tuple(scene[k].clone().requires_grad_(True) for k in names)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_pixel_centre_convention():
    # a tiny Gaussian at continuous (u + 0.5, v + 0.5) lights pixel (u, v) symmetrically
    K = torch.tensor([[50.0, 0, 10.0], [0, 50.0, 8.0], [0, 0, 1]])
    u, v = 6, 11
    z = 5.0
    x, y = (u + 0.5 - 10.0) / 50.0 * z, (v + 0.5 - 8.0) / 50.0 * z
    out = rasterize(
        torch.tensor([[x, y, z]]),
        torch.tensor([[1.0, 0, 0, 0]]),
        torch.full((1, 3), 0.01),
        torch.tensor([0.9]),
        torch.ones(1, 3),
        torch.ones(1),
        torch.eye(4),
        K,
        20,
        16,
    )
    a = out.alpha
    assert tuple((a == a.max()).nonzero()[0].tolist()) == (v, u)
    assert torch.allclose(a[v, u - 1], a[v, u + 1]) and torch.allclose(a[v - 1, u], a[v + 1, u])
    assert out.depth[v, u].item() == pytest.approx(z, rel=1e-5)


def test_staticness_zero_neither_shows_nor_occludes():
    scene = random_scene(seed=5)
    scene["staticness"] = torch.ones(60)
    base = rasterize(**scene)
    hidden = dict(scene)
    hidden["staticness"] = scene["staticness"].clone()
    hidden["staticness"][:20] = 0.0
    removed = {
        k: (v[20:] if k in ("means", "quats", "scales", "opacities", "colors", "staticness") else v)
        for k, v in scene.items()
    }
    out_hidden = rasterize(**hidden)
    out_removed = rasterize(**removed)
    assert torch.allclose(out_hidden.color, out_removed.color, atol=1e-6)
    assert not torch.allclose(base.color, out_hidden.color, atol=1e-3)


def test_staticness_one_is_standard_splatting():
    scene = random_scene(seed=6)
    scene["staticness"] = torch.ones(60)
    ref = rasterize_dense(**scene)
    out = rasterize(**scene)
    assert torch.allclose(out.color, ref["color"], atol=1e-4)


def test_empty_and_culled_give_background():
    bg = torch.tensor([0.1, 0.2, 0.3])
    empty = rasterize(
        torch.zeros(0, 3),
        torch.zeros(0, 4),
        torch.zeros(0, 3),
        torch.zeros(0),
        torch.zeros(0, 3),
        torch.zeros(0),
        torch.eye(4),
        torch.eye(3),
        8,
        6,
        background=bg,
    )
    assert empty.color.shape == (6, 8, 3) and torch.allclose(empty.color, bg.expand(6, 8, 3))
    assert torch.all(empty.alpha == 0) and torch.all(empty.depth == 0)
    scene = random_scene(seed=7)
    scene["means"] = scene["means"] * torch.tensor([1.0, 1.0, -1.0])  # all behind the camera
    behind = rasterize(**scene, background=bg)
    assert torch.all(behind.alpha == 0) and behind.num_entries == 0


def test_bad_inputs_give_clear_errors():
    scene = random_scene(seed=8)
    with pytest.raises(ValueError, match="quats must have shape"):
        rasterize(**{**scene, "quats": scene["quats"][:, :3]})
    with pytest.raises(ValueError, match="opacities must have shape"):
        rasterize(**{**scene, "opacities": scene["opacities"][:10]})
    bad = scene["means"].clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="means contains NaN"):
        rasterize(**{**scene, "means": bad})
    with pytest.raises(ValueError, match="width and height"):
        rasterize(**{**scene, "width": 0})
    with pytest.raises(ValueError, match="T_cam_world"):
        rasterize(**{**scene, "T_cam_world": torch.eye(3)})
    with pytest.raises(ValueError, match="float64"):
        rasterize(**{**scene, "colors": scene["colors"].double()})


def test_projection_matches_pinhole_and_culls_near():
    means = torch.tensor([[0.5, -0.25, 2.0], [0.0, 0.0, 0.005]])
    K = torch.tensor([[100.0, 0, 50.0], [0, 110.0, 40.0], [0, 0, 1]])
    m2, conics, z, valid = project_gaussians(
        means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), 0.1), torch.eye(4), K, 100, 80
    )
    assert torch.allclose(m2[0], torch.tensor([100 * 0.25 + 50, 110 * -0.125 + 40]))
    assert valid.tolist() == [True, False]
    # isotropic sigma = 0.1 at z = 2 with f = 100: 2D variance (f sigma / z)^2 + 0.3 (on-axis
    # x-term)
    assert conics[0, 1].abs() > 0  # off-centre point: the Jacobian couples x and y


def test_bench_scene_pairs_cover_screen():
    scene = bench_scene(2000)
    out = rasterize(**scene)
    assert out.alpha.mean() > 0.05 and out.num_cells > 0


def test_tile_test_minimum_over_a_rectangle_matches_dense_sampling():
    # the exact tile test evaluates q only on the two edges that face the ellipse's centre
    from splatting.rasterizer import _min_q_outside

    g = torch.Generator().manual_seed(3)
    n = 1000
    f64 = torch.float64
    L = torch.randn(n, 2, 2, generator=g, dtype=f64)
    A = L @ L.transpose(1, 2) + 0.05 * torch.eye(2, dtype=f64)  # positive definite conics
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
    X0 = torch.randn(n, generator=g, dtype=f64) * 6
    Y0 = torch.randn(n, generator=g, dtype=f64) * 6
    X1 = X0 + 0.5 + 7 * torch.rand(n, generator=g, dtype=f64)
    Y1 = Y0 + 0.5 + 7 * torch.rand(n, generator=g, dtype=f64)
    outside = ~((X0 <= 0) & (X1 >= 0) & (Y0 <= 0) & (Y1 >= 0))
    got = _min_q_outside(a, b, c, X0, X1, Y0, Y1)[outside]
    s = torch.linspace(0, 1, 81, dtype=f64)
    X = X0[:, None, None] + (X1 - X0)[:, None, None] * s[None, :, None]
    Y = Y0[:, None, None] + (Y1 - Y0)[:, None, None] * s[None, None, :]
    q = a[:, None, None] * X**2 + 2 * b[:, None, None] * X * Y + c[:, None, None] * Y**2
    sampled = q.flatten(1).min(1).values[outside]

    def edge_min(fixed, lo, hi, vertical):  # exact minimum of q along one edge
        free = torch.minimum(torch.maximum(-b * fixed / (c if vertical else a), lo), hi)
        X, Y = (fixed, free) if vertical else (free, fixed)
        return a * X * X + 2 * b * X * Y + c * Y * Y

    four = (
        torch.stack(
            [edge_min(x, Y0, Y1, True) for x in (X0, X1)]
            + [edge_min(y, X0, X1, False) for y in (Y0, Y1)]
        )
        .min(0)
        .values[outside]
    )
    assert outside.sum() > 700
    assert torch.allclose(got, four, rtol=1e-12, atol=1e-12)  # the two facing edges suffice
    assert (got <= sampled + 1e-9).all()  # never above a value on the rectangle
    assert ((sampled - got) <= 0.05 * (1 + sampled)).all()  # and near the sampled minimum
