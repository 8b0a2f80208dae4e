import math

import pytest
import torch
import torch.nn.functional as F

from splatting.losses import photometric_loss, psnr, ssim


def ssim_2d_reference(a, b):
    x = torch.arange(11.0) - 5
    g = torch.exp(-(x**2) / (2 * 1.5**2))
    g = g / g.sum()
    w = (g[:, None] * g[None]).expand(3, 1, 11, 11)
    X, Y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]

    def f(t):
        return F.conv2d(t, w, padding=5, groups=3)

    m1, m2 = f(X), f(Y)
    s1, s2, s12 = f(X * X) - m1**2, f(Y * Y) - m2**2, f(X * Y) - m1 * m2
    c1, c2 = 0.01**2, 0.03**2
    return (((2 * m1 * m2 + c1) * (2 * s12 + c2)) / ((m1**2 + m2**2 + c1) * (s1 + s2 + c2))).mean()


def test_ssim_matches_2d_window_definition():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(30, 40, 3, generator=g)
    b = (a + 0.1 * torch.randn(30, 40, 3, generator=g)).clamp(0, 1)
    assert float(ssim(a, b)) == pytest.approx(float(ssim_2d_reference(a, b)), abs=1e-5)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)


def test_psnr_known_value_and_mask():
    a = torch.zeros(4, 4, 3)
    b = torch.full((4, 4, 3), 0.1)
    assert psnr(a, b) == pytest.approx(20.0)
    mask = torch.zeros(4, 4, dtype=torch.bool)
    mask[0, 0] = True
    b[1:] = 0.5
    assert psnr(a, b, mask) == pytest.approx(20.0)
    assert math.isnan(psnr(a, b, torch.zeros(4, 4, dtype=torch.bool)))


def test_weighted_loss_ignores_zero_weight_pixels():
    a = torch.rand(20, 20, 3)
    b = a.clone()
    b[:5] = 1 - b[:5]
    w = torch.ones(20, 20)
    w[:5] = 0
    assert float(photometric_loss(a, b, w, ssim_lambda=0.0)) == pytest.approx(0.0, abs=1e-7)
    assert float(photometric_loss(a, b, None, ssim_lambda=0.0)) > 0.05


def test_ssim_shape_error():
    with pytest.raises(ValueError, match="ssim"):
        ssim(torch.zeros(4, 4, 3), torch.zeros(4, 5, 3))


def test_photometric_loss_gradcheck_float64(device):
    g = torch.Generator().manual_seed(2)
    a = torch.rand(13, 14, 3, generator=g, dtype=torch.float64).to(device).requires_grad_(True)
    b = torch.rand(13, 14, 3, generator=g, dtype=torch.float64).to(device)
    w = (torch.rand(13, 14, generator=g, dtype=torch.float64) > 0.3).double().to(device)
    for weight in (None, w):
        assert torch.autograd.gradcheck(
            lambda x, weight=weight: photometric_loss(x, b, weight, ssim_lambda=0.2), (a,)
        )
    # the SSIM term alone, through its windows
    assert torch.autograd.gradcheck(lambda x: ssim(x, b, w), (a,))


def test_photometric_loss_follows_the_device(device):
    a = torch.rand(12, 12, 3, device=device)
    loss = photometric_loss(
        a, torch.rand(12, 12, 3, device=device), torch.ones(12, 12, device=device)
    )
    assert loss.device.type == device.type and loss.shape == ()
