"""Training Gaussians against images: Adam per parameter group, 3DGS learning rates, densification,
SH degree schedule, optional camera pose refinement, per-pixel loss weights, checkpoint/resume.

    result = train(params, views, TrainConfig(iterations=3000), checkpoint="ckpt.pt")
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from common.atomic import atomic_path
from common.threads import warm_up as warm_up_threads
from splatting import strategy
from splatting.gaussians import Gaussians, activate, check_params, colors_from_sh, sh_degree_of
from splatting.losses import photometric_loss, psnr
from splatting.rasterizer import RasterSettings, RenderOutput, rasterize


@dataclass
class TrainConfig:
    iterations: int = 3000
    sh_degree: int = 3  # highest SH degree used (params may hold more bands)
    sh_increase_every: int = 1000  # raise the active degree by one every this many iterations
    ssim_lambda: float = 0.2
    lr_means: float = 1.6e-4  # x scene scale, decayed exponentially to lr_means_final
    lr_means_final: float = 1.6e-6
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    lr_staticness: float = 1e-2
    train_staticness: bool = True
    pose_refine: bool = False  # learn a small SE(3) correction per camera
    lr_pose: float = 1e-4
    background: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # train against a random background colour each iteration (as 3DGS's --random_background): a
    # surface then cannot stay partly transparent and let the fixed background stand in for its
    # colour, so the model is opaque wherever it is seen. Right for photographs, which the scene
    # covers everywhere; a target with empty space around an object needs the fixed background.
    random_background: bool = True
    seed: int = 0  # in the pipeline, added to the top-level seed (which also draws the demo scene)
    log_every: int = 50
    checkpoint_every: int = 500  # iterations between checkpoints (when a path is given)
    # coarse to fine: [scale, until] pairs train at ``scale`` x the views' size until that share
    # of the iterations (e.g. [[0.25, 0.3], [0.5, 0.6]]: a quarter, then half size, then full
    # size from 60% on); an iteration at half size costs about a quarter. [] = full size only
    resolution_schedule: list[list[float]] = field(default_factory=list)
    densify: strategy.DensifyConfig = field(default_factory=strategy.DensifyConfig)


def _unit_float(x: Tensor, dtype: torch.dtype) -> Tensor:
    """Images as floats in [0, 1]: uint8 ones divided by 255 in ``dtype``, floats as they are."""
    return x.to(dtype) / 255.0 if x.dtype == torch.uint8 else x


@dataclass
class TrainViews:
    images: Tensor  # [V, H, W, 3] float in [0, 1], or uint8 (a quarter of the memory)
    K: Tensor  # [V, 3, 3]
    T_cam_world: Tensor  # [V, 4, 4]
    weights: Tensor | None = (
        None  # [V, H, W] per-pixel loss weight (e.g. 1 = static), None = all ones
    )

    def __post_init__(self) -> None:
        v = self.images.shape[0]
        if self.images.dim() != 4 or self.images.shape[-1] != 3:
            raise ValueError(
                f"TrainViews.images must be [V, H, W, 3], got {tuple(self.images.shape)}"
            )
        if self.images.dtype != torch.uint8 and not self.images.dtype.is_floating_point:
            raise ValueError(f"TrainViews.images must be floats or uint8, got {self.images.dtype}")
        if self.K.shape != (v, 3, 3) or self.T_cam_world.shape != (v, 4, 4):
            raise ValueError(
                f"TrainViews: K {tuple(self.K.shape)} / "
                f"T_cam_world {tuple(self.T_cam_world.shape)} must be [V,3,3] / [V,4,4]"
            )
        if self.weights is not None and self.weights.shape != self.images.shape[:3]:
            raise ValueError(
                f"TrainViews.weights {tuple(self.weights.shape)} "
                f"must be [V, H, W] = {tuple(self.images.shape[:3])}"
            )

    def image(self, v: int) -> Tensor:
        """[H, W, 3] view v as floats in [0, 1] (in K's dtype when stored as uint8)."""
        return _unit_float(self.images[v], self.K.dtype)

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])


@dataclass
class TrainResult:
    params: Gaussians
    T_cam_world: Tensor  # [V, 4, 4] (refined when pose refinement is on)
    curve: list[dict]  # {"step", "loss", "psnr", "gaussians", "wall_s"} every log_every steps
    seconds: float  # wall time of the whole training, across resumes
    cpu_seconds: float  # process CPU time of the whole training, across resumes
    resumed_from: int = 0  # step of the checkpoint this call resumed from (0 = a fresh start)


def se3_exp(xi: Tensor) -> Tensor:
    """[V, 6] twists (rho, omega) -> [V, 4, 4] rigid transforms (matrix exponential)."""
    v = xi.shape[0]
    m = torch.zeros(v, 4, 4, dtype=xi.dtype, device=xi.device)
    rho, w = xi[:, :3], xi[:, 3:]
    m[:, 0, 1], m[:, 0, 2], m[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    m[:, 1, 0], m[:, 2, 0], m[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    m[:, :3, 3] = rho
    return torch.linalg.matrix_exp(m)


def camera_centers(T_cam_world: Tensor) -> Tensor:
    """[V, 4, 4] -> [V, 3] camera centres in world coordinates."""
    R, t = T_cam_world[:, :3, :3], T_cam_world[:, :3, 3]
    return -(R.transpose(1, 2) @ t[..., None])[..., 0]


def scene_scale(T_cam_world: Tensor, means: Tensor) -> float:
    """Scale for position learning rates and size thresholds: the camera spread (x1.1, as 3DGS),
    but at least a quarter of the median camera-to-Gaussian distance (cameras that only rotate)."""
    c = camera_centers(T_cam_world)
    spread = float((c - c.mean(0)).norm(dim=-1).max()) * 1.1
    if means.shape[0]:
        sub = means[:: max(1, means.shape[0] // 5000)]
        dist = float(torch.cdist(c.to(sub.dtype), sub).median())
    else:
        dist = 1.0
    return max(spread, 0.25 * dist, 1e-6)


def render(
    params: Gaussians,
    T_cam_world: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    sh_degree: int | None = None,
    background: Tensor | None = None,
    use_staticness: bool = True,
    settings: RasterSettings = RasterSettings(),
) -> RenderOutput:
    """Render raw Gaussian parameters from one camera (T_cam_world [4, 4], K [3, 3])."""
    act = activate(params)
    center = camera_centers(T_cam_world[None])[0]
    colors = colors_from_sh(params, center, sh_degree)
    stat = act.staticness if use_staticness else torch.ones_like(act.staticness)
    return rasterize(
        act.means,
        act.quats,
        act.scales,
        act.opacities,
        colors,
        stat,
        T_cam_world,
        K,
        width,
        height,
        background=background,
        settings=settings,
    )


@torch.no_grad()
def render_views(
    params: Gaussians, T_cam_world: Tensor, K: Tensor, width: int, height: int, **kw
) -> Tensor:
    """Colour renders [V, H, W, 3] clamped to [0, 1]."""
    return torch.stack(
        [
            render(params, T, k, width, height, **kw).color.clamp(0, 1)
            for T, k in zip(T_cam_world, K)
        ]
    )


def _make_optimizers(
    params: Gaussians, cfg: TrainConfig, scale: float
) -> dict[str, torch.optim.Optimizer]:
    lrs = {
        "means": cfg.lr_means * scale,
        "scales": cfg.lr_scales,
        "quats": cfg.lr_quats,
        "opacities": cfg.lr_opacities,
        "sh0": cfg.lr_sh0,
        "shN": cfg.lr_shN,
        "staticness": cfg.lr_staticness if cfg.train_staticness else 0.0,
    }
    opts = {}
    for name, lr in lrs.items():
        if lr > 0 and params[name].numel() > 0:
            opts[name] = torch.optim.Adam([params[name]], lr=lr, eps=1e-15)
    return opts


@dataclass
class _State:
    """Everything a training carries from one iteration to the next (what a checkpoint holds)."""

    params: Gaussians
    optimizers: dict[str, torch.optim.Optimizer]
    pose_delta: Tensor  # [V, 6] twists of the pose corrections
    pose_opt: torch.optim.Optimizer | None
    densify: dict[str, Tensor]  # splatting.strategy's statistics
    gen: torch.Generator  # the view order and densification
    bg_gen: torch.Generator  # the random backgrounds (its own stream: the view order is unchanged)
    curve: list[dict] = field(default_factory=list)
    step: int = 0  # iterations done
    order: list[int] = field(default_factory=list)  # views left in the current epoch
    running: float | None = None  # smoothed loss
    spent: tuple[float, float] = (0.0, 0.0)  # wall and CPU seconds of earlier (resumed) calls


def _fresh_state(params: Gaussians, cfg: TrainConfig, scale: float, views: int) -> _State:
    dev, dt = params["means"].device, params["means"].dtype
    params = {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}
    pose_delta = torch.zeros(views, 6, dtype=dt, device=dev, requires_grad=cfg.pose_refine)
    return _State(
        params=params,
        optimizers=_make_optimizers(params, cfg, scale),
        pose_delta=pose_delta,
        pose_opt=torch.optim.Adam([pose_delta], lr=cfg.lr_pose) if cfg.pose_refine else None,
        densify=strategy.init_state(params["means"].shape[0], dev),
        gen=torch.Generator().manual_seed(cfg.seed),
        bg_gen=torch.Generator().manual_seed(cfg.seed + 1),
    )


def _resume(state: _State, path: Path, cfg: TrainConfig, scale: float) -> _State:
    """``state`` replaced by the checkpoint at ``path`` (written by :func:`_save`)."""
    saved = torch.load(path, map_location=state.params["means"].device, weights_only=False)
    params = {k: v.detach().clone().requires_grad_(True) for k, v in saved["params"].items()}
    optimizers = _make_optimizers(params, cfg, scale)
    for name, opt in optimizers.items():
        opt.load_state_dict(saved["optimizers"][name])
    pose_delta, pose_opt = state.pose_delta, state.pose_opt
    if pose_opt is not None:
        pose_delta = saved["pose_delta"].clone().requires_grad_(True)
        pose_opt = torch.optim.Adam([pose_delta], lr=cfg.lr_pose)
        pose_opt.load_state_dict(saved["pose_opt"])
    state.gen.set_state(saved["generator"])
    if "bg_generator" in saved:
        state.bg_gen.set_state(saved["bg_generator"])
    return _State(
        params=params,
        optimizers=optimizers,
        pose_delta=pose_delta,
        pose_opt=pose_opt,
        densify=saved["densify"],
        gen=state.gen,
        bg_gen=state.bg_gen,
        curve=saved["curve"],
        step=saved["step"],
        order=saved["order"],
        running=saved["running"],
        spent=tuple(saved.get("spent", (0.0, 0.0))),
    )


def _save(state: _State, path: Path, step: int, spent: tuple[float, float]) -> None:
    payload = {
        "params": {k: v.detach() for k, v in state.params.items()},
        "optimizers": {k: o.state_dict() for k, o in state.optimizers.items()},
        "pose_delta": state.pose_delta.detach(),
        "pose_opt": state.pose_opt.state_dict() if state.pose_opt is not None else None,
        "densify": state.densify,
        "generator": state.gen.get_state(),
        "bg_generator": state.bg_gen.get_state(),
        "curve": state.curve,
        "step": step,
        "order": state.order,
        "running": state.running,
        "spent": spent,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def scaled_views(views: TrainViews, scale: float) -> TrainViews:
    """The views at ``scale`` x their size: images and weights averaged over the pixels they
    cover, intrinsics scaled (pixel centres at +0.5 stay so)."""
    if scale == 1.0:
        return views
    H, W = views.height, views.width
    h, w = max(1, round(H * scale)), max(1, round(W * scale))
    src = _unit_float(views.images, views.K.dtype)
    images = torch.nn.functional.interpolate(
        src.permute(0, 3, 1, 2), size=(h, w), mode="area"
    ).permute(0, 2, 3, 1)
    weights = None
    if views.weights is not None:
        weights = torch.nn.functional.interpolate(views.weights[:, None], size=(h, w), mode="area")[
            :, 0
        ]
    K = views.K.clone()
    K[:, 0] *= w / W
    K[:, 1] *= h / H
    return TrainViews(images.contiguous(), K, views.T_cam_world, weights)


def _level(cfg: TrainConfig, step: int) -> float:
    """The resolution scale of iteration ``step`` (1-based) under ``cfg.resolution_schedule``."""
    frac = (step - 1) / max(cfg.iterations, 1)
    for scale, until in cfg.resolution_schedule:
        if frac < until:
            return float(scale)
    return 1.0


def _pose(state: _State, T0: Tensor, v: int, cfg: TrainConfig) -> Tensor:
    """[4, 4] the pose of view v, with its learned correction when pose refinement is on."""
    return se3_exp(state.pose_delta[v : v + 1])[0] @ T0[v] if cfg.pose_refine else T0[v]


def _step(
    state: _State,
    data: TrainViews,
    step: int,
    cfg: TrainConfig,
    scale: float,
    background: Tensor,
) -> tuple[RenderOutput, Tensor, int]:
    """One iteration on the next view of the epoch: learning rate, render, loss, gradients,
    optimiser steps, densification. Returns the render, the loss and the view's index."""
    V, H, W = data.images.shape[0], data.height, data.width
    if "means" in state.optimizers:
        decay = math.log(cfg.lr_means_final / cfg.lr_means) if cfg.lr_means > 0 else 0.0
        frac = (step - 1) / max(cfg.iterations - 1, 1)
        state.optimizers["means"].param_groups[0]["lr"] = (
            cfg.lr_means * scale * math.exp(decay * frac)
        )
    if not state.order:
        state.order = torch.randperm(V, generator=state.gen).tolist()
    v = state.order.pop()
    max_degree = min(cfg.sh_degree, sh_degree_of(state.params))
    degree = min(max_degree, (step - 1) // max(cfg.sh_increase_every, 1))
    T = _pose(state, data.T_cam_world, v, cfg)
    out = render(state.params, T, data.K[v], W, H, sh_degree=degree, background=background)
    out.means2d.retain_grad()
    weight = None if data.weights is None else data.weights[v]
    loss = photometric_loss(out.color, data.image(v), weight, cfg.ssim_lambda)
    loss.backward()
    if out.means2d.grad is not None:
        strategy.accumulate(state.densify, out.means2d.grad, out.radii, W, H)
    for opt in [*state.optimizers.values(), state.pose_opt]:
        if opt is not None:
            opt.step()
            opt.zero_grad(set_to_none=True)
    strategy.refine(
        state.params,
        state.optimizers,
        state.densify,
        cfg.densify,
        step,
        cfg.iterations,
        scale,
        state.gen,
    )
    return out, loss.detach(), v


def _curve_point(
    state: _State, data: TrainViews, out: RenderOutput, v: int, step: int, wall_s: float
) -> dict:
    """The training curve's entry after ``step``: smoothed loss, PSNR of the view just trained
    (on its weighted pixels), model size."""
    with torch.no_grad():
        mask = None if data.weights is None else data.weights[v] > 0.5
        p = psnr(out.color.detach().clamp(0, 1), data.image(v), mask)
    return {
        "step": step,
        "loss": round(state.running, 6),
        "psnr": round(p, 3),
        "gaussians": int(state.params["means"].shape[0]),
        "wall_s": round(wall_s, 2),
    }


def train(
    params: Gaussians,
    views: TrainViews,
    cfg: TrainConfig | None = None,
    *,
    checkpoint: str | Path | None = None,
    progress: bool = True,
    desc: str = "splatting",
    callback: Callable[[int, Gaussians], None] | None = None,
) -> TrainResult:
    """Optimise ``params`` (raw parameter dict, see splatting.gaussians) against ``views``.

    With ``checkpoint``, the state is saved there every ``cfg.checkpoint_every`` iterations and a
    later call with the same path resumes from it (same result as an uninterrupted run).
    ``callback(step, params)`` is called after every iteration."""
    cfg = cfg or TrainConfig()
    warm_up_threads()  # a resumed run must compute what the interrupted one did (common/threads.py)
    check_params(params)
    dev, dt = params["means"].device, params["means"].dtype
    data = TrainViews(
        images=views.images.to(dev)
        if views.images.dtype == torch.uint8
        else views.images.to(dev, dt),
        K=views.K.to(dev, dt),
        T_cam_world=views.T_cam_world.to(dev, dt),
        weights=None if views.weights is None else views.weights.to(dev, dt),
    )
    V = data.images.shape[0]
    levels = {1.0: data}
    for level_scale, _ in cfg.resolution_schedule:
        if not 0 < level_scale <= 1:
            raise ValueError(f"resolution_schedule: scale {level_scale} must be in (0, 1]")
        levels.setdefault(float(level_scale), scaled_views(data, float(level_scale)))
    bg = torch.tensor(cfg.background, dtype=dt, device=dev)
    scale = scene_scale(data.T_cam_world, params["means"].detach())
    state = _fresh_state(params, cfg, scale, V)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.is_file():
        state = _resume(state, ckpt, cfg, scale)
    start_step = state.step
    t0, c0 = time.perf_counter(), time.process_time()

    def elapsed() -> tuple[float, float]:
        return state.spent[0] + time.perf_counter() - t0, state.spent[1] + time.process_time() - c0

    bar = tqdm(
        range(start_step + 1, cfg.iterations + 1), desc=desc, disable=not progress, leave=False
    )
    for step in bar:
        if cfg.random_background:
            bg = torch.rand(bg.shape[0], generator=state.bg_gen, dtype=dt).to(dev)
        level = levels[_level(cfg, step)]
        out, loss, v = _step(state, level, step, cfg, scale, bg)
        lv = float(loss)
        state.running = lv if state.running is None else 0.9 * state.running + 0.1 * lv
        if step % cfg.log_every == 0 or step == cfg.iterations:
            point = _curve_point(state, level, out, v, step, elapsed()[0])
            state.curve.append(point)
            bar.set_postfix(
                loss=f"{state.running:.4f}", psnr=f"{point['psnr']:.2f}", n=point["gaussians"]
            )
        every = cfg.checkpoint_every
        if ckpt is not None and every and step % every == 0 and step < cfg.iterations:
            _save(state, ckpt, step, elapsed())
        if callback is not None:
            callback(step, state.params)
    bar.close()
    if ckpt is not None:
        _save(state, ckpt, cfg.iterations, elapsed())
    with torch.no_grad():
        T0 = data.T_cam_world
        T_final = (
            torch.stack([_pose(state, T0, i, cfg) for i in range(V)]) if cfg.pose_refine else T0
        )
    wall, cpu = elapsed()
    return TrainResult(
        params={k: v.detach() for k, v in state.params.items()},
        T_cam_world=T_final.detach(),
        curve=state.curve,
        seconds=wall,
        cpu_seconds=cpu,
        resumed_from=start_step,
    )
