"""Image losses and quality metrics (definitions as in DESIGN.md).

PSNR = 10 log10(1 / MSE) on RGB in [0, 1]. SSIM: 11x11 Gaussian window (sigma 1.5), C1 = 0.01^2,
C2 = 0.03^2, computed per channel over the valid ("same"-padded, zero-padded) window and averaged —
the form used by 3DGS codebases.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

C1 = 0.01**2
C2 = 0.03**2


def _gaussian_1d(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_map(img1: Tensor, img2: Tensor, window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """Per-pixel SSIM [H, W] (mean over channels) of two [H, W, C] images in [0, 1]."""
    if img1.shape != img2.shape or img1.dim() != 3:
        raise ValueError(
            f"ssim: images must both be [H, W, C], got {tuple(img1.shape)} and {tuple(img2.shape)}"
        )
    c = img1.shape[-1]
    x = img1.permute(2, 0, 1)[None]
    y = img2.permute(2, 0, 1)[None]
    g = _gaussian_1d(window_size, sigma, img1.dtype, img1.device)
    # the 2D Gaussian window is separable: filter rows, then columns (zero padding, same size)
    wx = g.view(1, 1, 1, -1).expand(5 * c, 1, 1, window_size)
    wy = g.view(1, 1, -1, 1).expand(5 * c, 1, window_size, 1)
    pad = window_size // 2
    # one pass for all five moments; in channels-last memory the CPU's depthwise convolutions
    # (and their backward) are 1.7x faster, with the same values bit for bit
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1).contiguous(
        memory_format=torch.channels_last
    )
    f = F.conv2d(
        F.conv2d(stack, wx, padding=(0, pad), groups=5 * c), wy, padding=(pad, 0), groups=5 * c
    )
    mu1, mu2, xx, yy, xy = f.split(c, dim=1)
    mu1_sq, mu2_sq, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    s1, s2, s12 = xx - mu1_sq, yy - mu2_sq, xy - mu12
    m = ((2 * mu12 + C1) * (2 * s12 + C2)) / ((mu1_sq + mu2_sq + C1) * (s1 + s2 + C2))
    return m[0].mean(0)


def ssim(img1: Tensor, img2: Tensor, weight: Tensor | None = None) -> Tensor:
    """Mean SSIM of two [H, W, C] images, optionally weighted per pixel by ``weight`` [H, W]."""
    m = ssim_map(img1, img2)
    if weight is None:
        return m.mean()
    return (m * weight).sum() / weight.sum().clamp_min(1e-8)


def psnr(img1: Tensor, img2: Tensor, mask: Tensor | None = None) -> float:
    """PSNR in dB of [H, W, C] images in [0, 1], over the pixels where ``mask`` [H, W] is True."""
    diff = (img1.float() - img2.float()) ** 2
    if mask is not None:
        if not bool(mask.any()):
            return float("nan")
        diff = diff[mask]
    mse = float(diff.mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


def photometric_loss(
    render: Tensor,
    target: Tensor,
    weight: Tensor | None = None,
    ssim_lambda: float = 0.2,
) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), each averaged with the per-pixel ``weight`` [H, W].

    The SSIM map is averaged with the weights; SSIM compares 11x11 windows, so the term of a
    weighted pixel still sees the colours of its zero-weight (dynamic) neighbours.
    """
    l1 = (render - target).abs().mean(-1)
    if weight is None:
        l1 = l1.mean()
    else:
        l1 = (l1 * weight).sum() / weight.sum().clamp_min(1e-8)
    if ssim_lambda == 0:
        return l1
    return (1 - ssim_lambda) * l1 + ssim_lambda * (1 - ssim(render, target, weight))
