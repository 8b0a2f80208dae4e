"""Data contracts of the geometry stage (see DESIGN.md): plain dataclasses of numpy arrays.

Conventions: images RGB uint8; OpenCV pinhole cameras (x right, y down, z forward);
``T_cam_world`` maps world points into the camera; the centre of pixel (u, v) is at continuous
coordinates (u + 0.5, v + 0.5) (COLMAP's convention); masks are bool with True = dynamic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic import atomic_write_json, read_json


@dataclass
class Video:
    frames: np.ndarray  # [N, H, W, 3] uint8
    names: list[str]  # N frame names (file names of the source frames)
    gt_masks: np.ndarray | None = None  # [N, H, W] bool, True = dynamic
    source: str = ""  # where the frames came from
    fps: float | None = None
    # Ground-truth masks at the source resolution (masks are scored there) and that resolution
    # as (width, height); None when the frames were not resized.
    gt_masks_full: np.ndarray | None = None  # [N, H0, W0] bool
    full_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.frames.ndim != 4 or self.frames.shape[-1] != 3 or self.frames.dtype != np.uint8:
            raise ValueError(
                f"Video.frames must be [N, H, W, 3] uint8, got {self.frames.shape} "
                f"{self.frames.dtype}"
            )
        if len(self.names) != len(self.frames):
            raise ValueError(f"Video has {len(self.frames)} frames but {len(self.names)} names")
        if self.gt_masks is not None and self.gt_masks.shape != self.frames.shape[:3]:
            raise ValueError(
                f"Video.gt_masks shape {self.gt_masks.shape} != frames {self.frames.shape[:3]}"
            )
        if self.gt_masks_full is not None:
            if self.gt_masks_full.ndim != 3 or len(self.gt_masks_full) != len(self.frames):
                raise ValueError(
                    f"Video.gt_masks_full must be [N, H0, W0], got {self.gt_masks_full.shape}"
                )
            size = (int(self.gt_masks_full.shape[2]), int(self.gt_masks_full.shape[1]))
            if self.full_size is not None and tuple(self.full_size) != size:
                raise ValueError(
                    f"Video.gt_masks_full is {size[0]}x{size[1]} but full_size is {self.full_size}"
                )

    @property
    def height(self) -> int:
        return int(self.frames.shape[1])

    @property
    def width(self) -> int:
        return int(self.frames.shape[2])

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def masks_for_scoring(self) -> np.ndarray | None:  # [N, H0, W0] bool
        """Ground-truth masks at the source resolution (falls back to ``gt_masks``)."""
        return self.gt_masks_full if self.gt_masks_full is not None else self.gt_masks


@dataclass
class Tracks:
    xy: np.ndarray  # [N, K, 2] float32 pixel positions (continuous, pixel centres at +0.5)
    visible: np.ndarray  # [N, K] bool


@dataclass
class Cameras:
    K: np.ndarray  # [N, 3, 3] float64 intrinsics in pixels
    T_cam_world: np.ndarray  # [N, 4, 4] float64
    width: int
    height: int
    names: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(
        default_factory=dict
    )  # how they were obtained (path taken, checks)

    def __post_init__(self) -> None:
        n = len(self.K)
        if self.K.shape != (n, 3, 3) or self.T_cam_world.shape != (n, 4, 4):
            raise ValueError(
                f"Cameras: K {self.K.shape} and T_cam_world {self.T_cam_world.shape} must be "
                "[N,3,3], [N,4,4]"
            )

    def __len__(self) -> int:
        return len(self.K)

    @property
    def T_world_cam(self) -> np.ndarray:  # [N, 4, 4]
        return np.linalg.inv(self.T_cam_world)

    def scaled(self, width: int, height: int) -> Cameras:
        """The same cameras for images resized to width x height."""
        sx, sy = width / self.width, height / self.height
        S = np.diag([sx, sy, 1.0])
        return Cameras(
            S @ self.K, self.T_cam_world.copy(), width, height, list(self.names), dict(self.info)
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "convention": (
                "OpenCV axes; T_cam_world maps world to camera; pixel centre at (u+0.5, v+0.5)"
            ),
            "frames": [
                {"name": name, "K": K.tolist(), "T_cam_world": T.tolist()}
                for name, K, T in zip(self._names(), self.K, self.T_cam_world)
            ],
            "info": self.info,
        }

    def _names(self) -> list[str]:
        return self.names if self.names else [f"{i:05d}" for i in range(len(self))]

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> Cameras:
        data = read_json(path)
        try:
            frames = data["frames"]
            K = np.array([f["K"] for f in frames], dtype=np.float64).reshape(-1, 3, 3)
            T = np.array([f["T_cam_world"] for f in frames], dtype=np.float64).reshape(-1, 4, 4)
            return cls(
                K,
                T,
                int(data["width"]),
                int(data["height"]),
                [f["name"] for f in frames],
                data.get("info", {}),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path} is not a valid cameras.json ({e})") from e


@dataclass
class SparsePoints:
    """Sparse 3D points of a reconstruction, in the world frame of the matching ``Cameras``."""

    xyz: np.ndarray  # [P, 3] float64
    rgb: np.ndarray  # [P, 3] uint8
    error: np.ndarray  # [P] float64 mean reprojection error in pixels (0 = unknown)
    # Optional observations (which frame sees which point where), for COLMAP export and checks.
    obs_frame: np.ndarray | None = None  # [M] int64 frame index
    obs_point: np.ndarray | None = None  # [M] int64 index into xyz
    obs_xy: np.ndarray | None = None  # [M, 2] float32 pixel position (centres at +0.5)

    def __post_init__(self) -> None:
        p = len(self.xyz)
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(p, 3)
        self.rgb = np.asarray(self.rgb, dtype=np.uint8).reshape(p, 3)
        self.error = np.asarray(self.error, dtype=np.float64).reshape(p)
        obs = (self.obs_frame, self.obs_point, self.obs_xy)
        if any(o is not None for o in obs):
            if any(o is None for o in obs):
                raise ValueError("SparsePoints: obs_frame, obs_point and obs_xy go together")
            m = len(self.obs_frame)
            self.obs_frame = np.asarray(self.obs_frame, dtype=np.int64).reshape(m)
            self.obs_point = np.asarray(self.obs_point, dtype=np.int64).reshape(m)
            self.obs_xy = np.asarray(self.obs_xy, dtype=np.float32).reshape(m, 2)
            if m and (self.obs_point.min() < 0 or self.obs_point.max() >= p):
                raise ValueError("SparsePoints.obs_point indexes outside xyz")

    def __len__(self) -> int:
        return len(self.xyz)

    @classmethod
    def empty(cls) -> SparsePoints:
        return cls(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0))


@dataclass
class Depth:
    depth: np.ndarray  # [N, H, W] float32, 0 = unknown
    confidence: np.ndarray  # [N, H, W] float32 in [0, 1]


@dataclass
class Masks:
    coarse: np.ndarray  # [N, H, W] float32 probabilities of being dynamic
    final: np.ndarray  # [N, H, W] bool, True = dynamic
    # [N, H, W] bool what moves against the cameras (Algorithm 1 on the coarse masks) when the
    # final masks are the mask head's, which leave out what is not an object; None = ``final``
    motion: np.ndarray | None = None
