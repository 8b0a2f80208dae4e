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
    densify: strategy.DensifyConfig = field(default_factory=strategy.DensifyConfig)


@dataclass
class TrainViews:
    images: Tensor  # [V, H, W, 3] float in [0, 1]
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
        if self.K.shape != (v, 3, 3) or self.T_cam_world.shape != (v, 4, 4):
            raise ValueError(
                f"TrainViews: K {tuple(self.K.shape)} / T_cam_world {tuple(self.T_cam_world.shape)} must be [V,3,3] / [V,4,4]"
            )
        if self.weights is not None and self.weights.shape != self.images.shape[:3]:
            raise ValueError(
                f"TrainViews.weights {tuple(self.weights.shape)} must be [V, H, W] = {tuple(self.images.shape[:3])}"
            )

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
    images = views.images.to(dev, dt)
    weights = None if views.weights is None else views.weights.to(dev, dt)
    K_all = views.K.to(dev, dt)
    T0 = views.T_cam_world.to(dev, dt)
    V, H, W = images.shape[0], views.height, views.width
    bg = torch.tensor(cfg.background, dtype=dt, device=dev)
    max_degree = min(cfg.sh_degree, sh_degree_of(params))

    params = {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}
    scale = scene_scale(T0, params["means"].detach())
    optimizers = _make_optimizers(params, cfg, scale)
    pose_delta = torch.zeros(V, 6, dtype=dt, device=dev, requires_grad=cfg.pose_refine)
    pose_opt = torch.optim.Adam([pose_delta], lr=cfg.lr_pose) if cfg.pose_refine else None
    dstate = strategy.init_state(params["means"].shape[0], dev)
    gen = torch.Generator().manual_seed(cfg.seed)
    bg_gen = torch.Generator().manual_seed(cfg.seed + 1)  # its own stream: the view order is unchanged
    curve: list[dict] = []
    running: float | None = None
    start_step = 0
    spent = (0.0, 0.0)  # wall and CPU seconds of earlier calls that this one resumes
    order: list[int] = []
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.is_file():
        state = torch.load(ckpt, map_location=dev, weights_only=False)
        params = {k: v.detach().clone().requires_grad_(True) for k, v in state["params"].items()}
        optimizers = _make_optimizers(params, cfg, scale)
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        if pose_opt is not None:
            pose_delta = state["pose_delta"].clone().requires_grad_(True)
            pose_opt = torch.optim.Adam([pose_delta], lr=cfg.lr_pose)
            pose_opt.load_state_dict(state["pose_opt"])
        dstate = state["densify"]
        gen.set_state(state["generator"])
        if "bg_generator" in state:
            bg_gen.set_state(state["bg_generator"])
        curve, start_step, order = state["curve"], state["step"], state["order"]
        running = state["running"]
        spent = tuple(state.get("spent", (0.0, 0.0)))

    t0, c0 = time.perf_counter(), time.process_time()

    def elapsed() -> tuple[float, float]:
        return spent[0] + time.perf_counter() - t0, spent[1] + time.process_time() - c0

    def save(step: int) -> None:
        state = {
            "params": {k: v.detach() for k, v in params.items()},
            "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
            "pose_delta": pose_delta.detach(),
            "pose_opt": pose_opt.state_dict() if pose_opt is not None else None,
            "densify": dstate,
            "generator": gen.get_state(),
            "bg_generator": bg_gen.get_state(),
            "curve": curve,
            "step": step,
            "order": order,
            "running": running,
            "spent": elapsed(),
        }
        with atomic_path(ckpt) as tmp:
            torch.save(state, tmp)

    decay = math.log(cfg.lr_means_final / cfg.lr_means) if cfg.lr_means > 0 else 0.0
    bar = tqdm(
        range(start_step + 1, cfg.iterations + 1), desc=desc, disable=not progress, leave=False
    )
    for step in bar:
        if "means" in optimizers:
            frac = (step - 1) / max(cfg.iterations - 1, 1)
            optimizers["means"].param_groups[0]["lr"] = (
                cfg.lr_means * scale * math.exp(decay * frac)
            )
        if not order:
            order = torch.randperm(V, generator=gen).tolist()
        v = order.pop()
        T = se3_exp(pose_delta[v : v + 1])[0] @ T0[v] if cfg.pose_refine else T0[v]
        degree = min(max_degree, (step - 1) // max(cfg.sh_increase_every, 1))
        if cfg.random_background:
            bg = torch.rand(bg.shape[0], generator=bg_gen, dtype=dt).to(dev)
        out = render(params, T, K_all[v], W, H, sh_degree=degree, background=bg)
        out.means2d.retain_grad()
        loss = photometric_loss(
            out.color,
            images[v],
            None if weights is None else weights[v],
            cfg.ssim_lambda,
        )
        loss.backward()
        if out.means2d.grad is not None:
            strategy.accumulate(dstate, out.means2d.grad, out.radii, W, H)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        if pose_opt is not None:
            pose_opt.step()
            pose_opt.zero_grad(set_to_none=True)
        strategy.refine(params, optimizers, dstate, cfg.densify, step, cfg.iterations, scale, gen)
        lv = float(loss.detach())
        running = lv if running is None else 0.9 * running + 0.1 * lv
        if step % cfg.log_every == 0 or step == cfg.iterations:
            with torch.no_grad():
                mask = None if weights is None else weights[v] > 0.5
                p = psnr(out.color.detach().clamp(0, 1), images[v], mask)
            curve.append(
                {
                    "step": step,
                    "loss": round(running, 6),
                    "psnr": round(p, 3),
                    "gaussians": int(params["means"].shape[0]),
                    "wall_s": round(elapsed()[0], 2),
                }
            )
            bar.set_postfix(loss=f"{running:.4f}", psnr=f"{p:.2f}", n=params["means"].shape[0])
        if (
            ckpt is not None
            and cfg.checkpoint_every
            and step % cfg.checkpoint_every == 0
            and step < cfg.iterations
        ):
            save(step)
        if callback is not None:
            callback(step, params)
    bar.close()
    if ckpt is not None:
        save(cfg.iterations)
    with torch.no_grad():
        T_final = (
            torch.stack([se3_exp(pose_delta[i : i + 1])[0] @ T0[i] for i in range(V)])
            if cfg.pose_refine
            else T0
        )
    wall, cpu = elapsed()
    return TrainResult(
        params={k: v.detach() for k, v in params.items()},
        T_cam_world=T_final.detach(),
        curve=curve,
        seconds=wall,
        cpu_seconds=cpu,
        resumed_from=start_step,
    )
