"""splatting: a pure-PyTorch, CPU-capable differentiable Gaussian rasterizer with per-Gaussian
staticness, and the trainer that fits Gaussians to images with per-pixel loss weights.

    from splatting import rasterize, train, TrainConfig, TrainViews, load_ply

Gaussians are a plain dict of raw parameters (``splatting.gaussians``); activations are applied
in one place (``activate``).
"""

from splatting.gaussians import Gaussians, activate, load_ply, new_params, save_ply
from splatting.init import InitConfig, init_from_depth
from splatting.losses import photometric_loss, psnr, ssim
from splatting.rasterizer import RasterSettings, RenderOutput, rasterize
from splatting.strategy import DensifyConfig
from splatting.trainer import TrainConfig, TrainResult, TrainViews, render, render_views, train

__all__ = [
    "DensifyConfig",
    "Gaussians",
    "InitConfig",
    "RasterSettings",
    "RenderOutput",
    "TrainConfig",
    "TrainResult",
    "TrainViews",
    "activate",
    "init_from_depth",
    "load_ply",
    "new_params",
    "photometric_loss",
    "psnr",
    "rasterize",
    "render",
    "render_views",
    "save_ply",
    "ssim",
    "train",
]
