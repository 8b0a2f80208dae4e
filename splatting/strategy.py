"""Densification: a small config, a state dict, and pure tensor operations on the parameter dict.

Follows the adaptive density control of 3D Gaussian Splatting: Gaussians whose projected centre
keeps receiving large gradients are cloned (small ones) or split in two (large ones); nearly
transparent or huge Gaussians are pruned; opacities are periodically reset so that pruning can
find the Gaussians that are not needed. Optimizer moments follow every change.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from splatting.gaussians import Gaussians, logit, quat_to_rotmat


@dataclass
class DensifyConfig:
    enabled: bool = True
    start: int = 500  # first iteration that may densify
    stop_fraction: float = 0.5  # no densification after this fraction of the iterations
    every: int = 100
    reset_every: int = 3000  # opacity reset period (0 = never)
    grad_threshold: float = 0.0002  # mean view-space gradient (NDC units) that triggers growth
    grow_scale: float = 0.01  # clone below / split above this size, x scene scale
    prune_opacity: float = 0.005
    prune_scale: float = 0.1  # prune Gaussians larger than this, x scene scale (after a reset)
    max_gaussians: int = 2_000_000


def init_state(n: int, device: torch.device | str = "cpu") -> dict[str, Tensor]:
    return {"grad2d": torch.zeros(n, device=device), "count": torch.zeros(n, device=device)}


@torch.no_grad()
def accumulate(
    state: dict[str, Tensor], means2d_grad: Tensor, radii: Tensor, width: int, height: int
) -> None:
    """Add one view's screen-space gradient norms. means2d_grad: [N, 2] in pixels; radii: [N]."""
    g = means2d_grad.clone()
    g[:, 0] *= width / 2  # to NDC-scaled units, so the 3DGS threshold applies at any resolution
    g[:, 1] *= height / 2
    seen = radii > 0
    state["grad2d"][seen] += g[seen].norm(dim=-1).to(state["grad2d"].dtype)
    state["count"][seen] += 1


def _edit(
    params: Gaussians,
    optimizers: dict[str, torch.optim.Optimizer],
    fn: Callable[[str, Tensor], Tensor],
    moment_fn: Callable[[str, Tensor], Tensor],
) -> None:
    """Replace every parameter p by fn(name, p) and every optimizer moment m by
    moment_fn(name, m)."""
    for name in list(params):
        old = params[name]
        new = fn(name, old.detach()).requires_grad_(old.requires_grad)
        opt = optimizers.get(name)
        if opt is not None:
            for group in opt.param_groups:
                group["params"] = [new if p is old else p for p in group["params"]]
            st = opt.state.pop(old, None)
            if st is not None:
                for key in ("exp_avg", "exp_avg_sq"):
                    if key in st:
                        st[key] = moment_fn(name, st[key])
                opt.state[new] = st
        params[name] = new


def duplicate(params: Gaussians, optimizers: dict, mask: Tensor) -> None:
    """Append copies of the Gaussians in ``mask`` [N] (fresh optimizer moments)."""
    idx = mask.nonzero().squeeze(1)
    _edit(
        params,
        optimizers,
        lambda _n, p: torch.cat([p, p[idx]]),
        lambda _n, m: torch.cat([m, torch.zeros_like(m[idx])]),
    )


def split(
    params: Gaussians, optimizers: dict, mask: Tensor, generator: torch.Generator | None = None
) -> None:
    """Replace each Gaussian in ``mask`` by two samples from it with scales divided by 1.6."""
    idx = mask.nonzero().squeeze(1)
    rest = (~mask).nonzero().squeeze(1)
    scales = torch.exp(params["scales"][idx].detach())
    R = quat_to_rotmat(params["quats"][idx].detach())
    noise = torch.randn(2, len(idx), 3, generator=generator, dtype=scales.dtype).to(scales.device)
    offsets = torch.einsum("nij,bnj->bni", R, scales[None] * noise)  # [2, M, 3]

    def new_param(name: str, p: Tensor) -> Tensor:
        if name == "means":
            children = (p[idx][None] + offsets).reshape(-1, 3)
        elif name == "scales":
            children = (p[idx] - math.log(1.6)).repeat(2, 1)
        else:
            children = p[idx].repeat(2, *([1] * (p.dim() - 1)))
        return torch.cat([p[rest], children])

    def new_moment(_name: str, m: Tensor) -> Tensor:
        return torch.cat([m[rest], torch.zeros_like(m[idx]).repeat(2, *([1] * (m.dim() - 1)))])

    _edit(params, optimizers, new_param, new_moment)


def remove(params: Gaussians, optimizers: dict, mask: Tensor) -> None:
    """Delete the Gaussians in ``mask`` [N]."""
    keep = (~mask).nonzero().squeeze(1)
    _edit(params, optimizers, lambda _n, p: p[keep], lambda _n, m: m[keep])


def reset_opacity(params: Gaussians, optimizers: dict, value: float) -> None:
    """Clamp opacities to at most ``value`` and clear their optimizer moments."""
    cap = float(logit(torch.tensor(value)))

    def new_param(name: str, p: Tensor) -> Tensor:
        return p.clamp(max=cap) if name == "opacities" else p

    def new_moment(name: str, m: Tensor) -> Tensor:
        return torch.zeros_like(m) if name == "opacities" else m

    _edit(params, optimizers, new_param, new_moment)


@torch.no_grad()
def refine(
    params: Gaussians,
    optimizers: dict,
    state: dict[str, Tensor],
    cfg: DensifyConfig,
    step: int,
    total_steps: int,
    scene_scale: float,
    generator: torch.Generator | None = None,
) -> dict[str, int]:
    """Run the density control due at ``step`` (1-based); returns counts of what changed."""
    stats = {"cloned": 0, "split": 0, "pruned": 0, "reset": 0}
    if not cfg.enabled:
        return stats
    stop = int(cfg.stop_fraction * total_steps)
    if cfg.start < step <= stop and step % cfg.every == 0:
        n = params["means"].shape[0]
        avg = state["grad2d"] / state["count"].clamp_min(1)
        high = avg > cfg.grad_threshold
        room = max(cfg.max_gaussians - n, 0)
        if int(high.sum()) > room:  # keep the strongest within the budget
            keep = torch.topk(torch.where(high, avg, torch.zeros_like(avg)), room).indices
            high = torch.zeros_like(high)
            high[keep] = True
        small = torch.exp(params["scales"]).max(dim=-1).values <= cfg.grow_scale * scene_scale
        clone_mask = high & small
        split_mask = high & ~small
        duplicate(params, optimizers, clone_mask)
        split_mask = torch.cat(
            [
                split_mask,
                torch.zeros(int(clone_mask.sum()), dtype=torch.bool, device=split_mask.device),
            ]
        )
        split(params, optimizers, split_mask, generator)
        stats["cloned"], stats["split"] = int(clone_mask.sum()), int(split_mask.sum())
        opacity = torch.sigmoid(params["opacities"])
        prune = opacity < cfg.prune_opacity
        if cfg.reset_every and step > cfg.reset_every:
            prune |= torch.exp(params["scales"]).max(dim=-1).values > cfg.prune_scale * scene_scale
        if bool(prune.all()):
            prune[torch.argmax(opacity)] = False
        remove(params, optimizers, prune)
        stats["pruned"] = int(prune.sum())
        fresh = init_state(params["means"].shape[0], state["grad2d"].device)
        state.update(fresh)
    if cfg.reset_every and step % cfg.reset_every == 0 and step <= stop:
        reset_opacity(params, optimizers, 2 * cfg.prune_opacity)
        stats["reset"] = 1
    return stats
