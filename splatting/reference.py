"""A dense, obviously correct Gaussian rasterizer: every pixel against every Gaussian.

Memory is O(H * W * N): for tests and for timing comparisons on small scenes only. It shares no
code with ``splatting.rasterizer`` (projection included) so that each checks the other.
"""

from __future__ import annotations

import torch
from torch import Tensor


def rasterize_dense(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, C]
    staticness: Tensor,  # [N]
    T_cam_world: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    *,
    background: Tensor | None = None,  # [C]
    eps2d: float = 0.3,
    near: float = 0.01,
    alpha_min: float = 1.0 / 255.0,
    alpha_max: float = 0.99,
    transmittance_min: float = 1e-4,
) -> dict[str, Tensor]:
    """Returns {"color": [H, W, C], "alpha": [H, W], "depth_accum": [H, W]}."""
    n, ch = colors.shape
    dt, dev = means.dtype, means.device
    if background is None:
        background = torch.zeros(ch, dtype=dt, device=dev)

    # camera space
    Rc, tc = T_cam_world[:3, :3], T_cam_world[:3, 3]
    p = torch.einsum("ij,nj->ni", Rc, means) + tc
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    keep = z > near
    zs = torch.where(keep, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    # 3D covariance R diag(s^2) R^T
    q = quats / quats.norm(dim=-1, keepdim=True)
    w_, i_, j_, k_ = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = torch.stack(
        [
            torch.stack(
                [1 - 2 * (j_**2 + k_**2), 2 * (i_ * j_ - k_ * w_), 2 * (i_ * k_ + j_ * w_)], -1
            ),
            torch.stack(
                [2 * (i_ * j_ + k_ * w_), 1 - 2 * (i_**2 + k_**2), 2 * (j_ * k_ - i_ * w_)], -1
            ),
            torch.stack(
                [2 * (i_ * k_ - j_ * w_), 2 * (j_ * k_ + i_ * w_), 1 - 2 * (i_**2 + j_**2)], -1
            ),
        ],
        dim=-2,
    )
    cov3 = R @ torch.diag_embed(scales**2) @ R.transpose(-1, -2)
    cov_cam = Rc @ cov3 @ Rc.T

    # perspective Jacobian at the (frustum-clamped) position
    tx = torch.clamp(
        x / zs, min=-(cx / fx + 0.3 * width / fx), max=(width - cx) / fx + 0.3 * width / fx
    )
    ty = torch.clamp(
        y / zs, min=-(cy / fy + 0.3 * height / fy), max=(height - cy) / fy + 0.3 * height / fy
    )
    J = torch.zeros(n, 2, 3, dtype=dt, device=dev)
    J[:, 0, 0] = fx / zs
    J[:, 0, 2] = -fx * tx / zs
    J[:, 1, 1] = fy / zs
    J[:, 1, 2] = -fy * ty / zs
    cov2 = J @ cov_cam @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=dt, device=dev)
    conic = torch.linalg.inv(cov2)
    mean2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)

    # every pixel centre against every Gaussian
    vs, us = torch.meshgrid(
        torch.arange(height, dtype=dt, device=dev),
        torch.arange(width, dtype=dt, device=dev),
        indexing="ij",
    )
    pix = torch.stack([us + 0.5, vs + 0.5], -1).reshape(-1, 1, 2)  # [HW, 1, 2]
    d = pix - mean2d[None]  # [HW, N, 2]
    power = torch.einsum("pni,nij,pnj->pn", d, conic, d)
    alpha = opacities[None] * torch.exp(-0.5 * power)
    alpha = torch.clamp(alpha, max=alpha_max)
    alpha = torch.where((alpha >= alpha_min) & keep[None], alpha, torch.zeros_like(alpha))

    # front to back
    order = torch.argsort(torch.where(keep, z, torch.full_like(z, float("inf"))), stable=True)
    beta = (staticness[None] * alpha)[:, order]
    t_incl = torch.cumprod(1 - beta, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    weight = torch.where(t_incl >= transmittance_min, beta * t_excl, torch.zeros_like(beta))
    acc_alpha = weight.sum(1)
    color = weight @ colors[order] + (1 - acc_alpha)[:, None] * background
    depth = weight @ z[order]
    return {
        "color": color.reshape(height, width, ch),
        "alpha": acc_alpha.reshape(height, width),
        "depth_accum": depth.reshape(height, width),
    }
