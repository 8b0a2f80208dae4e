import math

import pytest
import torch

from splatting import strategy
from splatting.gaussians import new_params
from splatting.losses import psnr
from splatting.strategy import DensifyConfig
from splatting.trainer import (
    TrainConfig,
    TrainViews,
    render,
    render_views,
    scaled_views,
    scene_scale,
    se3_exp,
    train,
)


def look_at(eye: torch.Tensor, target: torch.Tensor = torch.zeros(3)) -> torch.Tensor:
    """T_cam_world of an OpenCV camera at ``eye`` looking at ``target`` (world y points down)."""
    f = torch.nn.functional.normalize(target - eye, dim=0)
    r = torch.nn.functional.normalize(torch.linalg.cross(f, torch.tensor([0.0, -1.0, 0.0])), dim=0)
    d = torch.linalg.cross(f, r)
    R = torch.stack([r, d, f])
    T = torch.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def orbit(views: int, radius: float = 3.0) -> torch.Tensor:
    Ts = []
    for i in range(views):
        a = 2 * math.pi * i / views
        el = 0.3 * math.sin(3 * a)
        eye = torch.tensor(
            [
                radius * math.cos(a) * math.cos(el),
                radius * math.sin(el),
                radius * math.sin(a) * math.cos(el),
            ]
        )
        Ts.append(look_at(eye))
    return torch.stack(Ts)


def gt_scene(n=150, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = new_params(
        torch.randn(n, 3, generator=g) * 0.5,
        torch.rand(n, 3, generator=g),
        torch.exp(torch.randn(n, 3, generator=g) * 0.3 - 2.5),
        opacity=0.8,
    )
    p["quats"] = torch.randn(n, 4, generator=g)
    return p


W, H = 64, 48
K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])

# the test scenes float in empty (black) space, so they train against the fixed black background
FAST = dict(
    lr_means=8e-4,
    lr_means_final=8e-6,
    lr_sh0=1e-2,
    lr_scales=1e-2,
    lr_quats=2e-3,
    sh_degree=0,
    random_background=False,
)


@pytest.fixture(scope="module")
def dataset():
    gt = gt_scene()
    Ts = orbit(24)
    Ks = K.expand(24, 3, 3)
    imgs = render_views(gt, Ts, Ks, W, H)
    return gt, Ts, Ks, imgs


def perturbed(gt, seed=1):
    g = torch.Generator().manual_seed(seed)
    n = gt["means"].shape[0]
    p = {k: v.clone() for k, v in gt.items()}
    p["means"] += 0.05 * torch.randn(n, 3, generator=g)
    p["sh0"] = torch.zeros_like(p["sh0"])
    p["scales"] += 0.3 * torch.randn(n, 3, generator=g)
    p["opacities"] = torch.zeros(n)
    p["quats"] = torch.randn(n, 4, generator=g)
    return p


@pytest.mark.slow
def test_fit_known_scene_held_out_psnr(dataset):
    gt, Ts, Ks, imgs = dataset
    train_ids = [i for i in range(24) if i % 6]
    test_ids = [i for i in range(24) if i % 6 == 0]
    init = perturbed(gt)
    before = [
        psnr(a, b)
        for a, b in zip(render_views(init, Ts[test_ids], Ks[test_ids], W, H), imgs[test_ids])
    ]
    cfg = TrainConfig(
        iterations=800,
        densify=DensifyConfig(
            start=100, every=100, reset_every=0, stop_fraction=0.6, max_gaussians=2000
        ),
        **FAST,
    )
    res = train(
        init, TrainViews(imgs[train_ids], Ks[train_ids], Ts[train_ids]), cfg, progress=False
    )
    after = [
        psnr(a, b)
        for a, b in zip(render_views(res.params, Ts[test_ids], Ks[test_ids], W, H), imgs[test_ids])
    ]
    assert max(before) < 20
    assert min(after) >= 30, after
    assert res.params["means"].shape[0] > 150  # densification grew the model
    assert res.curve[-1]["step"] == 800


def test_training_is_deterministic(dataset, device):
    gt, Ts, Ks, imgs = dataset
    views = TrainViews(imgs[:6], Ks[:6], Ts[:6])  # moved to the parameters' device by train()
    cfg = TrainConfig(iterations=30, densify=DensifyConfig(start=10, every=10), **FAST)

    def run():
        init = {k: v.to(device) for k, v in perturbed(gt).items()}
        return train(init, views, cfg, progress=False)

    a, b = run(), run()
    for k in a.params:
        assert a.params[k].device.type == device.type
        assert torch.equal(a.params[k], b.params[k]), k
    assert not torch.equal(a.params["means"], gt["means"].to(device))  # it trained


def test_checkpoint_resume_matches_uninterrupted(dataset, tmp_path):
    gt, Ts, Ks, imgs = dataset
    views = TrainViews(imgs[:6], Ks[:6], Ts[:6])
    cfg = TrainConfig(
        iterations=40,
        checkpoint_every=10,
        log_every=5,
        densify=DensifyConfig(start=5, every=10),
        **{**FAST, "random_background": True},  # its colour stream resumes too
    )
    full = train(perturbed(gt), views, cfg, progress=False)

    def crash(step, _params):
        if step == 25:
            raise KeyboardInterrupt

    ckpt = tmp_path / "ckpt.pt"
    with pytest.raises(KeyboardInterrupt):
        train(perturbed(gt), views, cfg, progress=False, checkpoint=ckpt, callback=crash)
    assert ckpt.is_file()
    resumed = train(perturbed(gt), views, cfg, progress=False, checkpoint=ckpt)
    for k in full.params:
        assert torch.allclose(full.params[k], resumed.params[k], atol=1e-6), k
    assert [c["step"] for c in resumed.curve] == [c["step"] for c in full.curve]
    # timings cover the whole training: the interrupted call's time carries over the resume
    assert full.resumed_from == 0 and resumed.resumed_from == 20
    times = [c["wall_s"] for c in resumed.curve]
    assert times == sorted(times) and resumed.seconds >= times[-1] - 0.01  # curve rounds to 0.01 s


def test_pose_refinement_recovers_perturbed_camera(dataset):
    gt, Ts, Ks, imgs = dataset
    T_noisy = se3_exp(torch.tensor([[0.03, -0.02, 0.02, 0.01, -0.015, 0.01]])) @ Ts[:1]
    cfg = TrainConfig(
        iterations=150,
        pose_refine=True,
        lr_pose=2e-3,
        lr_means=0,
        lr_scales=0,
        lr_quats=0,
        lr_opacities=0,
        lr_sh0=0,
        lr_shN=0,
        lr_staticness=0,
        random_background=False,
        ssim_lambda=0.0,
        densify=DensifyConfig(enabled=False),
    )
    res = train(gt, TrainViews(imgs[:1], Ks[:1], T_noisy), cfg, progress=False)
    err_before = (T_noisy[0] - Ts[0]).abs().max()
    err_after = (res.T_cam_world[0] - Ts[0]).abs().max()
    assert err_after < 0.3 * err_before, (err_before, err_after)


def test_loss_weights_exclude_pixels(dataset):
    gt, Ts, Ks, imgs = dataset
    corrupted = imgs[:8].clone()
    corrupted[:, 10:30, 20:45] = torch.tensor([1.0, 0.0, 1.0])  # a "moving object"
    weights = torch.ones(8, H, W)
    weights[:, 8:32, 18:47] = 0
    cfg = TrainConfig(iterations=120, densify=DensifyConfig(enabled=False), **FAST)
    masked = train(gt, TrainViews(corrupted, Ks[:8], Ts[:8], weights), cfg, progress=False)
    plain = train(gt, TrainViews(corrupted, Ks[:8], Ts[:8]), cfg, progress=False)
    region = torch.zeros(H, W, dtype=torch.bool)
    region[10:30, 20:45] = True
    r_masked = render_views(masked.params, Ts[:8], Ks[:8], W, H)
    r_plain = render_views(plain.params, Ts[:8], Ks[:8], W, H)
    p_masked = sum(psnr(a, b, region) for a, b in zip(r_masked, imgs[:8])) / 8
    p_plain = sum(psnr(a, b, region) for a, b in zip(r_plain, imgs[:8])) / 8
    assert p_masked > p_plain + 5


@pytest.mark.slow
def test_random_background_makes_a_covering_scene_opaque():
    # a wall behind the test scene covers every pixel, as a photograph's scene does: trained from
    # half-transparent Gaussians against black, the model can leave its surfaces see-through;
    # against
    # a random colour each iteration it cannot
    g = torch.Generator().manual_seed(3)
    ys, xs = torch.meshgrid(torch.linspace(-4, 4, 24), torch.linspace(-4, 4, 24), indexing="ij")
    wall = torch.stack([xs.flatten(), ys.flatten(), torch.full((576,), 2.5)], dim=1)
    n = wall.shape[0]
    scene = new_params(wall, torch.rand(n, 3, generator=g), torch.full((n, 3), 0.25), opacity=0.99)
    Ts = torch.stack(
        [
            look_at(torch.tensor([0.3 * i - 0.45, 0.0, -3.0]), torch.tensor([0.0, 0.0, 2.5]))
            for i in range(4)
        ]
    )
    Ks = K.expand(4, 3, 3)
    imgs = render_views(scene, Ts, Ks, W, H)
    start = {k: v.clone() for k, v in scene.items()}
    start["opacities"] = torch.full((n,), -2.5)  # opacity 0.08
    start["sh0"] = torch.zeros_like(scene["sh0"])

    def mean_alpha(random_background):
        cfg = TrainConfig(
            iterations=150,
            densify=DensifyConfig(enabled=False),
            **{**FAST, "random_background": random_background},
        )
        params = train(start, TrainViews(imgs, Ks, Ts), cfg, progress=False).params
        return float(torch.stack([render(params, T, k, W, H).alpha for T, k in zip(Ts, Ks)]).mean())

    fixed, rand = mean_alpha(False), mean_alpha(True)
    assert rand > 0.98 and 1 - rand < 0.5 * (1 - fixed), (fixed, rand)  # see-through part halved


def test_strategy_ops_keep_optimizer_in_step():
    p = {k: v.requires_grad_(True) for k, v in gt_scene(10).items()}
    opts = {k: torch.optim.Adam([v], lr=0.01) for k, v in p.items()}
    loss = sum((v**2).sum() for v in p.values())
    loss.backward()
    for o in opts.values():
        o.step()
    mask = torch.zeros(10, dtype=torch.bool)
    mask[[1, 4]] = True
    strategy.duplicate(p, opts, mask)
    assert p["means"].shape[0] == 12 and torch.equal(p["means"][10], p["means"][1])
    split = torch.zeros(12, dtype=torch.bool)
    split[0] = True
    strategy.split(p, opts, split, torch.Generator().manual_seed(0))
    assert p["means"].shape[0] == 13
    assert (
        torch.allclose(p["scales"][-1], p["scales"][-2])
        and p["scales"][-1][0] < p["scales"][0][0] + 1
    )
    strategy.remove(p, opts, torch.arange(13) < 3)
    assert p["means"].shape[0] == 10
    for k, v in p.items():
        st = opts[k].state[v]
        assert st["exp_avg"].shape == v.shape and opts[k].param_groups[0]["params"][0] is v
    for o in opts.values():  # the optimizer still works on the edited tensors
        o.zero_grad()
    sum((v**2).sum() for v in p.values()).backward()
    for o in opts.values():
        o.step()


def test_scene_scale_for_rotation_only_cameras():
    T = torch.eye(4).expand(5, 4, 4).clone()
    means = torch.randn(100, 3) + torch.tensor([0, 0, 10.0])
    assert scene_scale(T, means) == pytest.approx(2.5, rel=0.1)


def test_views_shape_checks():
    with pytest.raises(ValueError, match="weights"):
        TrainViews(
            torch.zeros(2, 4, 5, 3),
            torch.eye(3).expand(2, 3, 3),
            torch.eye(4).expand(2, 4, 4),
            torch.ones(2, 4, 4),
        )


def test_se3_exp_gradcheck_and_known_values(device):
    xi = torch.tensor(
        [[0.1, -0.2, 0.3, 0.05, -0.02, 0.03], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]],
        dtype=torch.float64,
        device=device,
    )
    T = se3_exp(xi)
    assert T.shape == (2, 4, 4) and T.device.type == device.type
    assert torch.allclose(T[1], torch.eye(4, dtype=torch.float64, device=device))
    R = T[0, :3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64, device=device), atol=1e-12)
    # a pure rotation about z by 0.3 rad
    rz = se3_exp(torch.tensor([[0, 0, 0, 0, 0, 0.3]], dtype=torch.float64, device=device))[0]
    c, s = math.cos(0.3), math.sin(0.3)
    expected = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64, device=device)
    assert torch.allclose(rz[:3, :3], expected, atol=1e-12)
    assert torch.autograd.gradcheck(se3_exp, (xi.clone().requires_grad_(True),))


def test_scaled_views_keep_the_projection_and_average_the_pixels(dataset):
    gt, Ts, Ks, imgs = dataset
    views = TrainViews(imgs[:3], Ks[:3], Ts[:3], torch.ones(3, H, W))
    half = scaled_views(views, 0.5)
    assert half.images.shape == (3, H // 2, W // 2, 3) and half.weights.shape == (3, H // 2, W // 2)
    assert torch.allclose(half.images[0, 3, 5], imgs[0, 6:8, 10:12].mean((0, 1)), atol=1e-6)
    # a point that projects to the centre of pixel (u, v) at full size lands at the centre of
    # the half-size pixel that covers it: (u + 0.5) / 2
    X = torch.tensor([0.3, -0.2, 4.0])
    full = Ks[0] @ (Ts[0][:3, :3] @ X + Ts[0][:3, 3])
    small = half.K[0] @ (Ts[0][:3, :3] @ X + Ts[0][:3, 3])
    assert torch.allclose(small[:2] / small[2], (full[:2] / full[2]) / 2, atol=1e-5)
    assert scaled_views(views, 1.0) is views


def test_a_resolution_schedule_trains_coarse_then_fine(dataset, monkeypatch):
    import splatting.trainer as trainer

    gt, Ts, Ks, imgs = dataset
    sizes = []
    real = trainer.render

    def spy(params, T, K, width, height, **kw):
        sizes.append((width, height))
        return real(params, T, K, width, height, **kw)

    monkeypatch.setattr(trainer, "render", spy)
    cfg = TrainConfig(
        iterations=10,
        resolution_schedule=[[0.25, 0.3], [0.5, 0.6]],
        densify=DensifyConfig(enabled=False),
        **FAST,
    )
    res = train(perturbed(gt), TrainViews(imgs[:4], Ks[:4], Ts[:4]), cfg, progress=False)
    assert sizes == [(16, 12)] * 3 + [(32, 24)] * 3 + [(64, 48)] * 4
    assert res.curve[-1]["step"] == 10
    with pytest.raises(ValueError, match="resolution_schedule"):
        train(
            gt,
            TrainViews(imgs[:2], Ks[:2], Ts[:2]),
            TrainConfig(iterations=1, resolution_schedule=[[2.0, 0.5]]),
            progress=False,
        )


def test_views_stored_as_uint8_train_as_their_floats(dataset):
    gt, Ts, Ks, imgs = dataset
    u8 = (imgs[:4] * 255).round().to(torch.uint8)
    cfg = TrainConfig(
        iterations=6, resolution_schedule=[[0.5, 0.5]], densify=DensifyConfig(enabled=False), **FAST
    )
    a = train(perturbed(gt), TrainViews(u8, Ks[:4], Ts[:4]), cfg, progress=False)
    b = train(perturbed(gt), TrainViews(u8.float() / 255.0, Ks[:4], Ts[:4]), cfg, progress=False)
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]), k
    assert a.curve == [{**p, "wall_s": a.curve[i]["wall_s"]} for i, p in enumerate(b.curve)]
    with pytest.raises(ValueError, match="floats or uint8"):
        TrainViews(u8.to(torch.int32), Ks[:4], Ts[:4])
