"""Read a reconstruction folder (or a bare 3DGS PLY) into display-ready arrays; no viser here.

Everything optional in the folder (cameras, COLMAP points, frames, masks, renders, metrics) may be
absent: the scene holds what is there and ``notes`` says what is not. Every file read lies inside
the folder given; a missing ``gaussians.ply`` or a malformed file is a ``ViewerInputError`` that
names the file.

Display units: viser packs covariances as float16, so a scene far from unit size is scaled
uniformly by a power of ten (``display_scale``, shown on the panel) to a radius of about 10, and
per-axis standard deviations are clamped to a range float16 holds (1e-7 ... 6e4 for variances).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from common.atomic import read_json
from recon.types import Cameras
from splatting.gaussians import Gaussians, covariances, load_ply

DYNAMIC_BELOW = 0.5  # a Gaussian is judged dynamic when sigmoid(staticness) < this
MIN_OPACITY = 1.0 / 255.0  # fainter Gaussians round to zero in the viewer's 8-bit opacity
TARGET_RADIUS = 10.0  # display radius a far-from-unit scene is scaled to
SANE_RADIUS = (1.0, 100.0)  # scenes with a radius in this range are shown in file units
STD_RANGE = (3e-4, 200.0)  # per-axis standard deviations (display units) float16 holds
IMAGE_EXTS = (".jpg", ".jpeg", ".png")

# thumbnail kinds: RGB images [h, w, 3] uint8 and masks [h, w] float32 in [0, 1]
IMAGE_KINDS = {"frame": "frames", "render": "renders"}
MASK_KINDS = {"mask": "masks", "mask_coarse": "masks_coarse"}


class ViewerInputError(ValueError):
    """An input the viewer cannot show; the message names the file and what to do."""


@dataclass
class ViewerConfig:
    host: str = "127.0.0.1"  # interface to bind; 0.0.0.0 exposes the viewer to the network
    port: int = 8080  # first port tried (the next free one is used when taken)
    max_splats: int = 500_000  # level-of-detail cap: more Gaussians are randomly subsampled
    max_points: int = 100_000  # cap on SfM points shown
    max_frustums: int = 100  # cap on camera frustums drawn (every k-th camera beyond it)
    thumb_width: int = 256  # width of the frame images shown in frustums
    seed: int = 0  # seed of the level-of-detail subsampling
    verbose: bool = True  # progress bars and viser's banner


@dataclass
class Splats:
    """Gaussians ready for ``viser``'s ``add_gaussian_splats`` (display units)."""

    centers: np.ndarray  # [M, 3] float32
    covariances: np.ndarray  # [M, 3, 3] float32
    rgbs: np.ndarray  # [M, 3] float32 in [0, 1], from the SH DC term
    opacities: np.ndarray  # [M, 1] float32 in [0, 1]
    dynamic: np.ndarray  # [M] bool, sigmoid(staticness) < DYNAMIC_BELOW
    num_in_file: int
    num_dynamic_in_file: int  # among the valid, visible Gaussians before subsampling
    num_invalid: int  # non-finite parameters: not shown
    num_transparent: int  # opacity below 1/255: not shown
    num_clamped: int  # shown Gaussians whose scales were clamped to the float16-safe range
    has_staticness: bool
    subsampled: bool  # the level-of-detail cap dropped some Gaussians

    def __len__(self) -> int:
        return int(self.centers.shape[0])


@dataclass
class ViewerScene:
    name: str
    source: Path  # the folder or PLY given
    splats: Splats
    center: np.ndarray  # [3] display units, robust centre of the Gaussians
    radius: float  # display units, 90th percentile distance of the Gaussians from ``center``
    up: np.ndarray  # [3] unit world up direction
    display_scale: float  # display units = file units * display_scale
    cameras: Cameras | None = None  # display units
    thumbnails: dict[str, list[np.ndarray | None]] = field(
        default_factory=dict
    )  # kind -> per camera
    points: np.ndarray | None = None  # [P, 3] float32 SfM points, display units
    point_colors: np.ndarray | None = None  # [P, 3] uint8
    num_points_in_file: int = 0
    metrics: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)  # what is absent or adjusted


# ---------------------------------------------------------------------------------------------
# Gaussians


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """[N] bool: row i of ``a`` [N, ...] is all finite."""
    if a.size == 0:
        return np.ones(len(a), bool)
    return np.isfinite(a.reshape(len(a), -1)).all(axis=1)


def splats_from_params(
    params: Gaussians,
    *,
    max_splats: int,
    seed: int = 0,
    display_scale: float = 1.0,
    has_staticness: bool = True,
) -> Splats:
    """Activated, level-of-detail-capped Gaussians in display units (file units * display_scale).

    Colours come from the SH DC term (view-independent), opacity through the sigmoid, covariances
    R diag(s^2) R^T from the normalised quaternions and exp(log scales).
    """
    if max_splats < 1:
        raise ViewerInputError(f"max_splats must be >= 1, got {max_splats}")
    p = {k: v.detach().cpu().to(torch.float64) for k, v in params.items()}
    n = int(p["means"].shape[0])
    valid = np.ones(n, bool)
    for key in ("means", "scales", "quats", "opacities", "sh0", "staticness"):
        valid &= _finite_rows(p[key].numpy())
    valid &= (p["quats"].norm(dim=-1) > 1e-12).numpy()
    opacity = torch.sigmoid(p["opacities"]).numpy()
    visible = valid & (opacity >= MIN_OPACITY)
    keep = np.flatnonzero(visible)
    dynamic_all = (torch.sigmoid(p["staticness"]).numpy() < DYNAMIC_BELOW) & visible
    subsampled = len(keep) > max_splats
    if subsampled:
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(keep, size=max_splats, replace=False))
    idx = torch.from_numpy(keep)
    log_std = p["scales"][idx] + math.log(display_scale)
    lo, hi = math.log(STD_RANGE[0]), math.log(STD_RANGE[1])
    num_clamped = int(((log_std < lo) | (log_std > hi)).any(dim=-1).sum())
    std = torch.exp(log_std.clamp(lo, hi))
    cov = covariances(p["quats"][idx], std)
    rgb = (0.5 + 0.28209479177387814 * p["sh0"][idx, 0]).clamp(0.0, 1.0)
    return Splats(
        centers=(p["means"][idx] * display_scale).numpy().astype(np.float32),  # [M, 3]
        covariances=cov.numpy().astype(np.float32),  # [M, 3, 3]
        rgbs=rgb.numpy().astype(np.float32),  # [M, 3]
        opacities=opacity[keep].astype(np.float32).reshape(-1, 1),  # [M, 1]
        dynamic=dynamic_all[keep],  # [M]
        num_in_file=n,
        num_dynamic_in_file=int(dynamic_all.sum()),
        num_invalid=int((~valid).sum()),
        num_transparent=int((valid & ~visible).sum()),
        num_clamped=num_clamped,
        has_staticness=has_staticness,
        subsampled=subsampled,
    )


def scene_extent(points: np.ndarray, *, max_samples: int = 100_000) -> tuple[np.ndarray, float]:
    """Robust centre [3] (median) and radius (90th percentile distance) of points [N, 3]."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"scene_extent: points must be [N, 3], got {points.shape}")
    if len(points) == 0:
        return np.zeros(3), 1.0
    if len(points) > max_samples:
        points = points[np.linspace(0, len(points) - 1, max_samples).astype(int)]
    center = np.median(points, axis=0)
    radius = float(np.percentile(np.linalg.norm(points - center, axis=1), 90))
    return center, radius if radius > 0 and math.isfinite(radius) else 1.0


def display_scale_for(radius: float) -> float:
    """1 for a scene radius in SANE_RADIUS, else the power of ten that brings it near
    TARGET_RADIUS."""
    if SANE_RADIUS[0] <= radius <= SANE_RADIUS[1]:
        return 1.0
    return float(10.0 ** round(math.log10(TARGET_RADIUS / radius)))


# ---------------------------------------------------------------------------------------------
# Cameras


def up_from_cameras(cameras: Cameras) -> np.ndarray | None:
    """World up [3]: the mean of the cameras' up axes (-y in OpenCV axes); None when they cancel."""
    R_world_cam = cameras.T_world_cam[:, :3, :3]  # [N, 3, 3]
    up = -R_world_cam[:, :, 1].mean(axis=0)
    norm = float(np.linalg.norm(up))
    return up / norm if norm > 0.3 else None


def scale_cameras(cameras: Cameras, scale: float) -> Cameras:
    """The same cameras with world units multiplied by ``scale``."""
    T = cameras.T_cam_world.copy()
    T[:, :3, 3] *= scale
    info = dict(cameras.info)
    return Cameras(cameras.K.copy(), T, cameras.width, cameras.height, list(cameras.names), info)


# ---------------------------------------------------------------------------------------------
# Files


def _inside(root: Path, path: Path) -> Path:
    """``path`` resolved; an error when it (e.g. through a link) leaves ``root``."""
    resolved = path.resolve()
    base = root.resolve()
    if resolved != base and base not in resolved.parents:
        raise ViewerInputError(
            f"{path} points outside {root}; the viewer reads only inside the folder it is given"
        )
    return resolved


def _indexed_files(root: Path, folder: Path, exts: tuple[str, ...]) -> dict[int, Path]:
    """Files of ``folder`` named by frame index (00000.png ...), keyed by that index."""
    found: dict[int, Path] = {}
    for f in sorted(folder.iterdir()):
        if f.suffix.lower() in exts and f.stem.isdigit() and f.is_file():
            found.setdefault(int(f.stem), _inside(root, f))
    return found


def _read_image(path: Path, size: tuple[int, int], grayscale: bool) -> np.ndarray:
    """RGB [h, w, 3] uint8 or, for masks, [h, w] float32 in [0, 1], resized to size = (w, h)."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8)
    img = (
        cv2.imdecode(data, cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
        if data.size
        else None
    )
    if img is None:
        raise ViewerInputError(
            f"{path} is not a readable image; delete it or rerun the stage that writes it"
        )
    interp = cv2.INTER_AREA if img.shape[1] > size[0] else cv2.INTER_LINEAR
    img = cv2.resize(img, size, interpolation=interp)
    if grayscale:
        return img.astype(np.float32) / 255.0
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_points3d_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP points3D.txt -> positions [P, 3] float64 and colours [P, 3] uint8."""
    xyz, rgb = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            parts = line.split()
            try:
                xyz.append([float(v) for v in parts[1:4]])
                rgb.append([int(v) for v in parts[4:7]])
                if len(parts) < 8 or len(xyz[-1]) != 3 or len(rgb[-1]) != 3:
                    raise ValueError("too few fields")
            except ValueError as e:
                raise ViewerInputError(
                    f"{path}:{lineno} is not a COLMAP points3D line "
                    f"(POINT3D_ID X Y Z R G B ERROR TRACK...): {e}; "
                    "delete the colmap folder or rerun the reconstruction"
                ) from e
    points = np.array(xyz, np.float64).reshape(-1, 3)
    colors = np.clip(np.array(rgb, np.int64).reshape(-1, 3), 0, 255).astype(np.uint8)
    return points, colors


def _ply_has_staticness(path: Path) -> bool:
    """Whether the PLY header declares a ``staticness`` vertex property (reads the header only)."""
    with open(path, "rb") as f:
        for _ in range(10_000):
            line = f.readline()
            if not line or line.strip() == b"end_header":
                break
            if line.split()[-1:] == [b"staticness"] and line.startswith(b"property"):
                return True
    return False


def _load_gaussians(path: Path, root: Path) -> tuple[Gaussians, bool]:
    """The Gaussians of ``path``; an error says how to get a readable file: the splat stage run
    again for an output folder (``root``), another file otherwise."""
    try:
        params = load_ply(path)
    except (OSError, ValueError, KeyError) as e:
        if root.is_dir():
            source = _scene_source(root)
            command = f"python apps/reconstruct.py {source or 'SCENE'} --out {root}"
            raise ViewerInputError(
                f"{e}; the output folder's model is damaged (an interrupted or failed write): "
                f"run the reconstruction again into it ({command}, with the same options), which "
                "recomputes its splat stage"
            ) from e
        raise ViewerInputError(
            f"{e}; pass an INRIA-layout 3DGS PLY (x y z f_dc_* opacity scale_* rot_*)"
        ) from e
    return params, _ply_has_staticness(path)


def _scene_source(root: Path) -> str | None:
    """The scene an output folder was made from (``scene.json``), if it says."""
    try:
        source = read_json(root / "scene.json").get("source")
    except (OSError, ValueError, AttributeError):
        return None
    return source if isinstance(source, str) else None


def _load_thumbnails(
    root: Path, cameras: Cameras, config: ViewerConfig, notes: list[str]
) -> dict[str, list[np.ndarray | None]]:
    w = min(config.thumb_width, cameras.width)
    size = (w, max(1, round(w * cameras.height / cameras.width)))
    n = len(cameras)
    out: dict[str, list[np.ndarray | None]] = {}
    for kind, folder_name in {**IMAGE_KINDS, **MASK_KINDS}.items():
        folder = root / folder_name
        if not folder.is_dir():
            continue
        files = _indexed_files(root, folder, IMAGE_EXTS if kind in IMAGE_KINDS else (".png",))
        extra = sum(i >= n for i in files)
        if extra:
            notes.append(f"{folder_name}/ has {extra} images beyond the {n} cameras: not shown")
        files = {i: f for i, f in files.items() if i < n}
        if not files:
            notes.append(f"{folder_name}/ holds no frame-indexed images (00000.png ...)")
            continue
        if len(files) < n:
            notes.append(f"{folder_name}/ has {len(files)} of {n} frames")
        thumbs: list[np.ndarray | None] = [None] * n
        for i, f in tqdm(
            sorted(files.items()),
            desc=f"reading {folder_name}",
            disable=not config.verbose,
            leave=False,
        ):
            thumbs[i] = _read_image(f, size, grayscale=kind in MASK_KINDS)
        out[kind] = thumbs
    return out


def _resolve_input(path: Path) -> tuple[Path, Path, str]:
    """(root, the PLY file, the scene's name) of an output folder or a bare ``.ply``."""
    if path.is_file() and path.suffix.lower() == ".ply":
        return path, path, path.stem
    if path.is_dir():
        ply_path = path / "gaussians.ply"
        if not ply_path.is_file():
            raise ViewerInputError(
                f"{ply_path} does not exist: pass an output folder of apps/reconstruct.py that "
                "finished the splatting stage, or a .ply file"
            )
        _inside(path, ply_path)
        return path, ply_path, path.resolve().name
    if path.exists():
        raise ViewerInputError(f"{path} is neither an output folder nor a .ply file")
    raise ViewerInputError(
        f"{path} does not exist: pass an output folder of apps/reconstruct.py or a .ply file"
    )


@dataclass
class _FolderExtras:
    """What an output folder holds besides the Gaussians."""

    cameras: Cameras | None = None
    points: np.ndarray | None = None  # [P, 3]
    point_colors: np.ndarray | None = None  # [P, 3] uint8
    metrics: dict | None = None


def _read_folder_extras(root: Path, notes: list[str]) -> _FolderExtras:
    """Cameras, SfM points and metrics of an output folder, each optional (``notes`` says what
    is missing); unreadable files are errors that name them."""
    out = _FolderExtras()
    cam_path = root / "cameras.json"
    if cam_path.is_file():
        try:
            out.cameras = Cameras.load(_inside(root, cam_path))
        except (FileNotFoundError, ValueError) as e:
            raise ViewerInputError(f"{e}; delete {cam_path} and rerun the reconstruction") from e
        if len(out.cameras) == 0:
            notes.append(f"{cam_path} lists no cameras")
            out.cameras = None
    else:
        notes.append("no cameras.json: no camera frustums")
    pts_path = root / "colmap" / "sparse" / "0" / "points3D.txt"
    if pts_path.is_file():
        out.points, out.point_colors = read_points3d_txt(_inside(root, pts_path))
    else:
        notes.append("no colmap/sparse/0/points3D.txt: no SfM points")
    met_path = root / "metrics.json"
    if met_path.is_file():
        try:
            out.metrics = read_json(_inside(root, met_path))
        except ValueError as e:
            raise ViewerInputError(str(e)) from e
        if not isinstance(out.metrics, dict):
            raise ViewerInputError(
                f"{met_path} must hold a JSON object, got {type(out.metrics).__name__}"
            )
    return out


def load_viewer_scene(path: str | Path, config: ViewerConfig | None = None) -> ViewerScene:
    """Read an output folder of ``reconstruct.py`` (or a bare INRIA 3DGS ``.ply``) for viewing."""
    config = config or ViewerConfig()
    path = Path(path)
    notes: list[str] = []
    root, ply_path, name = _resolve_input(path)
    params, has_staticness = _load_gaussians(ply_path, root)
    if len(params["means"]) == 0:
        raise ViewerInputError(f"{ply_path} holds no Gaussians; rerun the splatting stage")
    if not has_staticness:
        notes.append("the PLY has no staticness: every Gaussian is shown as static")
    extras = _read_folder_extras(root, notes) if root.is_dir() else _FolderExtras()
    cameras, points, point_colors = extras.cameras, extras.points, extras.point_colors
    num_points = 0 if points is None else len(points)
    scene = extras.metrics.get("scene") if extras.metrics else None
    if isinstance(scene, str) and Path(scene).name:
        name = Path(scene).name  # the pipeline records the scene's path

    means = params["means"].detach().cpu().numpy()
    _, radius = scene_extent(means[_finite_rows(means)])
    scale = display_scale_for(radius)
    if scale != 1.0:
        notes.append(
            f"shown at {scale:g}x the file's units (keeps viser's float16 covariances precise)"
        )
    splats = splats_from_params(
        params,
        max_splats=config.max_splats,
        seed=config.seed,
        display_scale=scale,
        has_staticness=has_staticness,
    )
    center, radius = scene_extent(splats.centers.astype(np.float64))

    thumbnails: dict[str, list[np.ndarray | None]] = {}
    if cameras is not None:
        cameras = scale_cameras(cameras, scale)
        thumbnails = _load_thumbnails(root, cameras, config, notes)
    elif root.is_dir():
        for folder in (*IMAGE_KINDS.values(), *MASK_KINDS.values()):
            if (root / folder).is_dir():
                notes.append(f"{folder}/ is not shown: it needs cameras.json")
    up = up_from_cameras(cameras) if cameras is not None else None
    if up is None:
        up = np.array([0.0, -1.0, 0.0])
        why = "the cameras disagree on up" if cameras is not None else "no cameras"
        notes.append(f"{why}: up direction assumed -y (OpenCV/COLMAP axes)")

    if points is not None:
        if len(points) > config.max_points:
            rng = np.random.default_rng(config.seed)
            sel = np.sort(rng.choice(len(points), config.max_points, replace=False))
            points, point_colors = points[sel], point_colors[sel]
        points = (points * scale).astype(np.float32)

    return ViewerScene(
        name=name,
        source=path,
        splats=splats,
        center=center,
        radius=radius,
        up=up,
        display_scale=scale,
        cameras=cameras,
        thumbnails=thumbnails,
        points=points,
        point_colors=point_colors,
        num_points_in_file=num_points,
        metrics=extras.metrics,
        notes=notes,
    )


def camera_pose(cameras: Cameras, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R_world_cam [3, 3] and centre [3] of camera ``i``."""
    T = cameras.T_world_cam[i]
    return T[:3, :3], T[:3, 3]


def vertical_fov(cameras: Cameras, i: int) -> float:
    """Vertical field of view (radians) of camera ``i``."""
    return float(2.0 * math.atan(cameras.height / (2.0 * cameras.K[i, 1, 1])))


def look_distance(
    splats: Splats, R_world_cam: np.ndarray, center: np.ndarray, fallback: float
) -> float:
    """Median depth of the Gaussians in front of a camera at ``center``, else ``fallback``."""
    if len(splats) == 0:
        return fallback
    pts = splats.centers[:: max(1, len(splats) // 20000)].astype(np.float64)
    depth = (pts - center) @ R_world_cam[:, 2]
    depth = depth[depth > 0]
    return float(np.median(depth)) if len(depth) else fallback


__all__ = [
    "DYNAMIC_BELOW",
    "Splats",
    "ViewerConfig",
    "ViewerInputError",
    "ViewerScene",
    "camera_pose",
    "display_scale_for",
    "load_viewer_scene",
    "look_distance",
    "read_points3d_txt",
    "scene_extent",
    "splats_from_params",
    "up_from_cameras",
    "vertical_fov",
]
