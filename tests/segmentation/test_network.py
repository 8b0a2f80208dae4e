import pytest
import torch

from segmentation.features import CH, CHANNEL_GROUPS, CHANNELS
from segmentation.network import NetworkConfig, TrajectoryClassifier, count_parameters

C = len(CHANNELS)


def _inputs(b=2, k=7, t=5, s=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    traj = torch.randn(b, k, t, C, generator=g)
    vis = torch.rand(b, k, t, generator=g) > 0.3
    vis[..., t // 2] = True
    sem = torch.randn(b, k, s, generator=g)
    return traj, vis, sem


def test_shapes_and_parameter_budget():
    model = TrajectoryClassifier()
    n = count_parameters(model)
    assert 0.5e6 < n <= 3e6, n
    traj, vis, sem = _inputs()
    out = model(traj, vis, sem)
    assert out.shape == (2, 7) and torch.isfinite(out).all()
    # the paper-sized variant still fits the 3M budget
    assert count_parameters(TrajectoryClassifier(NetworkConfig(dim=192))) <= 3e6


def test_padding_tracks_do_not_change_real_tracks():
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    traj, vis, sem = _inputs(b=1, k=6)
    base = model(traj, vis, sem, torch.ones(1, 6, dtype=torch.bool))
    pad = 5
    traj2 = torch.cat([traj, 100 * torch.randn(1, pad, *traj.shape[2:])], 1)
    vis2 = torch.cat([vis, torch.ones(1, pad, vis.shape[2], dtype=torch.bool)], 1)
    sem2 = torch.cat([sem, torch.randn(1, pad, sem.shape[2])], 1)
    mask = torch.zeros(1, 6 + pad, dtype=torch.bool)
    mask[:, :6] = True
    out = model(traj2, vis2, sem2, mask)
    assert torch.allclose(out[:, :6], base, atol=1e-5)


def test_tracks_are_mixed_along_time_and_across_tracks():
    torch.manual_seed(0)
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    traj, vis, sem = _inputs(b=1, k=6)
    base = model(traj, vis, sem)
    other = traj.clone()
    other[0, 1:] += 1.0  # change every track except track 0
    assert not torch.allclose(model(other, vis, sem)[0, 0], base[0, 0])


@pytest.mark.parametrize("switch,group", [("use_camera", "camera"), ("use_geometry", "geometry")])
def test_ablation_switches_ignore_their_channels(switch, group):
    torch.manual_seed(0)
    model = TrajectoryClassifier(
        NetworkConfig(dim=32, clusters=4, sem_dim=16, **{switch: False})
    ).eval()
    traj, vis, sem = _inputs()
    changed = traj.clone()
    changed[..., [CH[c] for c in CHANNEL_GROUPS[group]]] = 7.0
    assert torch.allclose(model(traj, vis, sem), model(changed, vis, sem))
    full = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16)).eval()
    assert not torch.allclose(full(traj, vis, sem), full(changed, vis, sem))


def test_no_aggregation_variant_and_gradients():
    model = TrajectoryClassifier(
        NetworkConfig(dim=32, clusters=4, sem_dim=16, use_aggregation=False)
    )
    traj, vis, sem = _inputs()
    out = model(traj, vis, sem)
    out.sum().backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    assert count_parameters(model) < count_parameters(
        TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16))
    )


def test_bad_shapes_raise():
    model = TrajectoryClassifier(NetworkConfig(dim=32, clusters=4, sem_dim=16))
    traj, vis, sem = _inputs()
    with pytest.raises(ValueError, match="traj"):
        model(traj[..., :5], vis, sem)
    with pytest.raises(ValueError, match="sem"):
        model(traj, vis, sem[..., :3])
