"""A learned mask head: the whole moving object from a frame and its coarse motion evidence.

The head is a small convolutional decoder over inputs that the masks stage already has or makes
from the frames:

- the frozen backbone's semantic maps (``semantic_maps``, stride 8),
- the frame,
- the coarse probability map splatted from the trajectory classifier,
- with ``flow_cue``, the residual flow against the frame's dominant (homography) motion towards its
  neighbours (:func:`flow_cue_maps`): dense motion evidence where the tracks are sparse or lost
  (fast, articulated movers), which the head weighs against the other inputs (it is also high on
  static parallax and on water).

It gives a per-pixel probability that the pixel belongs to a moving object: the coarse map says
*where* something moves, the image and the semantic features say *what the object is* (its whole
extent, and whether the evidence lies on a thing or on moving stuff such as water). The context
part works at stride 8 with dilated convolutions (a receptive field of about a third of a
427-px frame); the fine part at stride 2 sees the frame and the coarse map again to place the
outline.

    head, info = load_head()                      # the shipped weights
    prob = predict_masks(head, frames, sem, coarse)   # [N, H, W] float32

Weights are written by ``segmentation.head_training`` (``python apps/train_mask_head.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

DEFAULT_HEAD_WEIGHTS = Path(__file__).resolve().parent / "weights" / "mask_head.pt"


@dataclass
class HeadNetConfig:
    sem_channels: int = 176  # channels of the semantic maps (EfficientNet-Lite0: 24 + 40 + 112)
    dim: int = 48  # channels of the stride-8 context part
    fine: int = 16  # channels of the stride-2 part
    dilations: tuple[int, ...] = (1, 2, 4, 8)  # the context convolutions (stride-8 pixels)
    # a fourth input, the residual flow against the dominant (homography) motion
    # (flow_cue_maps): dense motion evidence where the tracks are sparse or lost; False for heads
    # trained without it
    flow_cue: bool = False
    flow_cue_unit: float = 0.0035  # its scale, a share of max(W, H): cue = 1 - exp(-r / unit)


@dataclass
class HeadConfig:
    """How the masks stage uses the head (``segmentation.head`` in the configs)."""

    enabled: bool = True  # False, or no weights file: the refinement alone (Algorithm 1)
    weights: str | None = None  # None = segmentation/weights/mask_head.pt
    threshold: float = 0.5  # pixels whose head probability is above this are dynamic
    # also run Algorithm 1 on the head's mask (grow it to the regions it overlaps)
    then_refine: bool = True
    # motion support: a connected region of the head's mask is kept only when at least this share
    # of it lies in the coarse mask (coarse probability above α); None keeps every region. Guards
    # against a salient object that nothing says is moving.
    min_support: float | None = 0.0


class MaskHead(nn.Module):
    def __init__(self, cfg: HeadNetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or HeadNetConfig()
        cues = 5 if cfg.flow_cue else 4  # image, coarse map (and the flow cue)
        self.proj = nn.Conv2d(cfg.sem_channels + cues, cfg.dim, 1)
        self.context = nn.ModuleList(
            nn.Conv2d(cfg.dim, cfg.dim, 3, padding=d, dilation=d) for d in cfg.dilations
        )
        self.fine = nn.Sequential(
            nn.Conv2d(cfg.dim + cues, cfg.fine, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.fine, cfg.fine, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.fine, 1, 1),
        )

    def forward(
        self,
        sem: torch.Tensor,
        image: torch.Tensor,
        prob: torch.Tensor,
        flow: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """sem [B, C, h, w] (stride 8), image [B, 3, H, W] in [0, 1], prob [B, 1, H, W] in [0, 1],
        flow [B, 1, H, W] in [0, 1] (heads built with ``flow_cue``) -> logits
        [B, 1, ceil(H / 2), ceil(W / 2)]."""
        if sem.shape[1] != self.cfg.sem_channels:
            raise ValueError(
                f"MaskHead: semantic maps with {sem.shape[1]} channels, the head was built for "
                f"{self.cfg.sem_channels} (another backbone?)"
            )
        h8, w8 = sem.shape[-2:]
        H, W = image.shape[-2:]
        if self.cfg.flow_cue != (flow is not None):
            raise ValueError(
                "MaskHead: this head was built "
                + ("with" if self.cfg.flow_cue else "without")
                + " the flow cue, and the call "
                + ("lacks it" if self.cfg.flow_cue else "gives one")
            )
        cue = torch.cat([image - 0.5, prob] + ([flow] if flow is not None else []), 1)
        x = torch.cat([sem, F.adaptive_avg_pool2d(cue, (h8, w8))], 1)
        x = F.relu(self.proj(x))
        for conv in self.context:
            x = x + F.relu(conv(x))
        size = (-(-H // 2), -(-W // 2))
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        cue2 = F.adaptive_avg_pool2d(cue, size)
        return self.fine(torch.cat([x, cue2], 1))


def save_head(path: str | Path, head: MaskHead, info: dict[str, Any]) -> None:
    """Weights (float16) + the network config + how they were trained (atomic)."""
    from common.atomic import atomic_path
    from common.config import to_dict

    state = {k: v.detach().cpu().half() for k, v in head.state_dict().items()}
    payload = {"state_dict": state, "network": to_dict(head.cfg), "info": info}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def head_weights_path(cfg: HeadConfig | None = None) -> Path:
    cfg = cfg or HeadConfig()
    return Path(cfg.weights) if cfg.weights else DEFAULT_HEAD_WEIGHTS


def add_head_folds_argument(parser) -> None:
    """The benchmarks' ``--head-folds DIR`` option (see :func:`fold_head`)."""
    parser.add_argument(
        "--head-folds",
        type=Path,
        default=None,
        metavar="DIR",
        help="each sequence's masks from the mask head DIR/NAME.pt (written by "
        "`apps/train_mask_head.py --leave-one-out`: a head that never saw the sequence)",
    )


def fold_head(folds: str | Path, name: str) -> Path:
    """The leave-one-out head of a video, ``folds/NAME.pt`` (benchmarks' ``--head-folds``); exits
    with a message when it is missing."""
    path = Path(folds) / f"{name}.pt"
    if not path.is_file():
        raise SystemExit(
            f"{path} does not exist: --head-folds takes the folder that "
            "`apps/train_mask_head.py --leave-one-out DIR` writes (DIR/folds), with every video"
        )
    return path


def load_head(
    path: str | Path | None = None, device: str | torch.device | None = None
) -> tuple[MaskHead, dict[str, Any]]:
    """Load weights written by :func:`save_head`: (head in eval mode, info)."""
    from common.config import build_config

    path = Path(path) if path is not None else DEFAULT_HEAD_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"mask-head weights {path} do not exist; train them with "
            "`python apps/train_mask_head.py`, set segmentation.head.weights to a trained file, "
            "or set segmentation.head.enabled=false"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        head = MaskHead(build_config(HeadNetConfig, payload["network"]))
        head.load_state_dict({k: v.float() for k, v in payload["state_dict"].items()})
    except Exception as e:  # unpickling and state-dict errors come in many types
        raise ValueError(
            f"{path} is not a mask-head file ({e}); retrain it with "
            "`python apps/train_mask_head.py` or point segmentation.head.weights elsewhere"
        ) from e
    head.eval()
    if device is not None:
        head.to(device)
    return head, dict(payload.get("info", {}))


def head_inputs(
    frames: np.ndarray,
    sem: np.ndarray,
    coarse: np.ndarray,
    device: torch.device | str = "cpu",
    flow: np.ndarray | None = None,
) -> tuple[torch.Tensor, ...]:
    """numpy frames [B, H, W, 3] uint8, sem [B, C, h, w], coarse [B, H, W] and optional flow cue
    [B, H, W] -> the head's float32 tensors (sem, image, coarse[, flow])."""
    image = torch.from_numpy(np.ascontiguousarray(frames)).to(device)
    image = image.permute(0, 3, 1, 2).float() / 255.0
    s = torch.from_numpy(np.ascontiguousarray(sem)).to(device).float()
    p = torch.from_numpy(np.ascontiguousarray(coarse)).to(device).float()[:, None]
    if flow is None:
        return s, image, p
    return s, image, p, torch.from_numpy(np.ascontiguousarray(flow)).to(device).float()[:, None]


def flow_cue_maps(frames: np.ndarray, unit: float = 0.0035) -> np.ndarray:
    """The head's flow cue, [N, H, W] float16 in [0, 1): 1 - exp(-r / (unit * max(W, H))) for
    the residual flow r (pixels) against the dominant motion towards the frame's neighbours
    (``segmentation.baseline.residual_maps`` at the frames' own size)."""
    from segmentation.baseline import BaselineConfig, residual_maps

    n, H, W = frames.shape[:3]
    scale = unit * max(W, H)
    out = np.zeros((n, H, W), np.float16)
    for t, r in enumerate(residual_maps(frames, BaselineConfig(width=W))):
        out[t] = -np.expm1(-r / scale)
    return out


def supported_regions(mask: np.ndarray, coarse: np.ndarray, min_support: float) -> np.ndarray:
    """[H, W] bool ``mask`` without its 8-connected regions of which the share inside ``coarse``
    ([H, W] bool) is not above ``min_support`` (at 0: regions with no coarse pixel)."""
    import cv2

    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    size = np.bincount(labels.ravel(), minlength=n)
    inside = np.bincount(labels.ravel(), weights=coarse.ravel().astype(np.float64), minlength=n)
    keep = inside > min_support * size
    keep[0] = False
    return keep[labels]


@torch.no_grad()
def predict_masks(
    head: MaskHead,
    frames: np.ndarray,  # [N, H, W, 3] uint8
    sem: np.ndarray,  # [N, C, h, w] semantic maps (stride 8)
    coarse: np.ndarray,  # [N, H, W] coarse probabilities
    *,
    flow: np.ndarray | None = None,  # [N, H, W] flow_cue_maps(frames); made here when needed
    batch: int = 8,
) -> np.ndarray:
    """The head's dynamic probability per pixel: [N, H, W] float32 in [0, 1]."""
    n, H, W = coarse.shape
    if frames.shape[:3] != (n, H, W) or len(sem) != n:
        raise ValueError(
            f"predict_masks: frames {frames.shape}, semantic maps {sem.shape} and coarse maps "
            f"{coarse.shape} disagree"
        )
    if not head.cfg.flow_cue:
        flow = None
    elif flow is None:
        flow = flow_cue_maps(frames, head.cfg.flow_cue_unit)
    device = next(head.parameters()).device
    out = np.zeros((n, H, W), np.float32)
    for i in range(0, n, batch):
        x = head_inputs(
            frames[i : i + batch],
            sem[i : i + batch],
            coarse[i : i + batch],
            device,
            None if flow is None else flow[i : i + batch],
        )
        logits = F.interpolate(head(*x), size=(H, W), mode="bilinear", align_corners=False)
        out[i : i + len(x[0])] = torch.sigmoid(logits)[:, 0].cpu().numpy()
    return out
