"""Dense point tracks from chained optical flow (OpenCV DIS) with occlusion checks.

Query points sit on a regular grid at pixel centres (continuous coordinates, the centre of pixel
(u, v) is (u + 0.5, v + 0.5)). The clip is processed in windows of ``window`` frames. Inside a
window, points move by the flow between consecutive frames; a point whose forward-backward flow
is inconsistent (it became occluded, or the flow there is unreliable) or that leaves the frame
is dropped for good. To stop chaining error from accumulating, the position of every point is
refined by a direct flow from the window's first frame (the anchor), initialised with the
chained flow. At every window start, grid cells that no live track covers get a new track.

    tracks = compute_tracks(video.frames, TrackConfig(grid=(100, 60)))
    tracks.xy        # [N, K, 2] float32, NaN where the track does not exist
    tracks.visible   # [N, K] bool, tracked and inside the frame
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from tqdm import tqdm

from recon.types import Tracks

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class FlowConfig:
    preset: str = "medium"  # DIS preset: ultrafast | fast | medium
    finest_scale: int = 0  # DIS finest pyramid level (0 = full resolution)
    variational_iters: int = 5  # DIS variational refinement iterations (0 = off)


@dataclass
class TrackConfig:
    grid: tuple[int, int] = (200, 200)  # query grid (nx, ny); the paper uses 200 x 200
    window: int = 10  # frames per window (paper: N = 10); anchors and re-seeding happen per window
    max_length: int | None = None  # drop tracks after this many frames (None: until lost)
    reseed: bool = True  # seed new tracks in empty grid cells at every window start
    flow: FlowConfig = field(default_factory=FlowConfig)
    anchor_refine: bool = True  # refine positions by direct flow from the window's first frame
    fb_abs: float = 1.5  # forward-backward tolerance: |f(x) + b(x + f(x))| < fb_abs + fb_rel |f(x)|
    fb_rel: float = 0.05
    refine_tol: float = 2.0  # keep the chained position where the refined one differs by more (px)
    # no tracks are seeded where the image has less texture than this: the smaller eigenvalue of
    # the structure tensor, (grey levels / px)^2; there the flow is made up by smoothing (0 = off)
    min_texture: float = 0.1


def check_frames(frames: np.ndarray, name: str = "frames") -> None:
    """Raise a ValueError naming ``name`` unless frames is a non-empty [N, H, W, 3] uint8 array."""
    if (
        not isinstance(frames, np.ndarray)
        or frames.ndim != 4
        or frames.shape[-1] != 3
        or frames.dtype != np.uint8
    ):
        got = (
            f"{frames.shape} {frames.dtype}"
            if isinstance(frames, np.ndarray)
            else type(frames).__name__
        )
        raise ValueError(f"{name} must be a [N, H, W, 3] uint8 array, got {got}")
    if len(frames) < 1:
        raise ValueError(f"{name} is empty")


def _gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        if img.dtype != np.uint8:
            raise ValueError(f"grey images must be uint8, got {img.dtype}")
        return img
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(
            f"images must be [H, W, 3] uint8 (or [H, W] uint8), got {img.shape} {img.dtype}"
        )
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def make_dis(cfg: FlowConfig | TrackConfig | None = None) -> cv2.DISOpticalFlow:
    """A DIS optical flow object configured from ``cfg`` (a FlowConfig, or a TrackConfig's flow)."""
    cfg = _flow_cfg(cfg)
    if cfg.preset not in DIS_PRESETS:
        raise ValueError(f"flow preset {cfg.preset!r} is not one of {sorted(DIS_PRESETS)}")
    dis = cv2.DISOpticalFlow_create(DIS_PRESETS[cfg.preset])
    dis.setFinestScale(int(cfg.finest_scale))
    dis.setVariationalRefinementIterations(int(cfg.variational_iters))
    return dis


def _flow_cfg(cfg: FlowConfig | TrackConfig | None) -> FlowConfig:
    if cfg is None:
        return FlowConfig()
    return cfg.flow if isinstance(cfg, TrackConfig) else cfg


def compute_flow(
    a: np.ndarray,
    b: np.ndarray,
    cfg: FlowConfig | TrackConfig | None = None,
    *,
    init: np.ndarray | None = None,
    dis: cv2.DISOpticalFlow | None = None,
) -> np.ndarray:
    """Dense optical flow from image a to image b: pixel (u, v) of a moves to (u, v) + flow[v, u].

    a, b: [H, W, 3] uint8 RGB (or [H, W] uint8 grey). init: optional [H, W, 2] initial flow.
    dis: a DIS object from make_dis to reuse for plain calls (calls with ``init`` always use a
    fresh one: in OpenCV 5 a DIS object that was given an initial flow keeps using one).
    Returns [H, W, 2] float32 (x, y) displacements in pixels.
    """
    ga, gb = _gray(a), _gray(b)
    if ga.shape != gb.shape:
        raise ValueError(f"compute_flow: image sizes differ, {ga.shape} vs {gb.shape}")
    if init is None:
        return (dis or make_dis(cfg)).calc(ga, gb, None)
    if init.shape != (*ga.shape, 2):
        raise ValueError(f"compute_flow: init must be {(*ga.shape, 2)}, got {init.shape}")
    fresh = make_dis(cfg)
    if hasattr(fresh, "setUseInitialFlow"):  # OpenCV 4 needs to be told to start from the flow
        fresh.setUseInitialFlow(True)
    return fresh.calc(ga, gb, np.array(init, dtype=np.float32, order="C"))


def masks_at_tracks(masks: np.ndarray, xy: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """[N, K] bool: ``masks`` [N, H, W] at the pixel of each track position ``xy`` [N, K, 2] (NaN
    outside a track's life; positions clamped into the image), False where not ``visible``
    [N, K]."""
    n, h, w = masks.shape
    u, v = pixels_at_tracks(xy, w, h)
    return masks[np.arange(n)[:, None], v, u] & visible


def pixels_at_tracks(xy: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel columns and rows (u, v) under track positions ``xy`` [..., 2] (NaN read as 0,
    clamped into the image)."""
    p = np.nan_to_num(xy)
    u = np.clip(np.floor(p[..., 0]).astype(int), 0, width - 1)
    v = np.clip(np.floor(p[..., 1]).astype(int), 0, height - 1)
    return u, v


def sample_flow(flow: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear flow at continuous points xy [K, 2] (pixel centres at +0.5). Returns [K, 2]."""
    if len(xy) == 0:
        return np.zeros((0, 2), np.float32)
    mx = np.ascontiguousarray(xy[:, 0:1] - 0.5, dtype=np.float32)
    my = np.ascontiguousarray(xy[:, 1:2] - 0.5, dtype=np.float32)
    out = np.empty((len(xy), 2), np.float32)
    for start in range(0, len(xy), 30000):  # remap wants maps smaller than 32767 rows
        sl = slice(start, start + 30000)
        out[sl] = cv2.remap(
            flow, mx[sl], my[sl], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )[:, 0]
    return out


def compose_flow(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Flow a->c from flows a->b and b->c (both [H, W, 2]): first(x) + second(x + first(x))."""
    h, w = first.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    moved = cv2.remap(
        second,
        gx + first[..., 0],
        gy + first[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return first + moved


def grid_points(width: int, height: int, nx: int, ny: int) -> np.ndarray:
    """A regular nx x ny grid of query points at pixel centres. Returns [ny * nx, 2] float32 (x, y).

    Point (i, j) sits at the centre of pixel (floor((i + 0.5) W / nx), floor((j + 0.5) H / ny)),
    i.e. at continuous coordinates ending in .5 (pixel centres at +0.5).
    """
    if nx < 1 or ny < 1 or nx > width or ny > height:
        raise ValueError(f"a grid of {nx}x{ny} points does not fit a {width}x{height} image")
    u = np.floor((np.arange(nx) + 0.5) * width / nx) + 0.5
    v = np.floor((np.arange(ny) + 0.5) * height / ny) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float32)


def structure_tensor(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Structure tensor (Ixx, Ixy, Iyy) [H, W] each of a grey image, (grey levels / px)^2.

    The image is blurred lightly first (sensor noise is not texture) and the tensor is averaged
    over a window about the size of a DIS patch.
    """
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    ix = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8
    iy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8
    return tuple(cv2.GaussianBlur(x, (0, 0), 3.0) for x in (ix * ix, ix * iy, iy * iy))


def texture_strength(gray: np.ndarray) -> np.ndarray:
    """Smaller eigenvalue [H, W] of the structure tensor: flow is ill-determined where it is
    small."""
    a, b, c = structure_tensor(gray)
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)


def _textured(seeds: np.ndarray, gray: np.ndarray, min_texture: float) -> np.ndarray:
    """The seeds [K, 2] that sit on enough texture."""
    if min_texture <= 0 or len(seeds) == 0:
        return seeds
    strength = texture_strength(gray)
    u = np.clip(seeds[:, 0].astype(np.int64), 0, gray.shape[1] - 1)
    v = np.clip(seeds[:, 1].astype(np.int64), 0, gray.shape[0] - 1)
    return seeds[strength[v, u] >= min_texture]


def _cells(xy: np.ndarray, width: int, height: int, nx: int, ny: int) -> np.ndarray:
    cx = np.clip((xy[:, 0] * nx / width).astype(np.int64), 0, nx - 1)
    cy = np.clip((xy[:, 1] * ny / height).astype(np.int64), 0, ny - 1)
    return cy * nx + cx


class _TrackStore:
    """Track positions as they are found, frame by frame (the live tracks' ids and positions),
    made [N, K] once at the end: no copy of the whole store when new tracks are seeded."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.count = 0
        self.start = np.zeros(0, np.int64)
        self._rows: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(n)]

    def add(self, t: int, xy: np.ndarray) -> np.ndarray:
        ids = np.arange(self.count, self.count + len(xy))
        self.count += len(xy)
        self.start = np.concatenate([self.start, np.full(len(xy), t)])
        self.put(t, ids, xy)
        return ids

    def put(self, t: int, ids: np.ndarray, xy: np.ndarray) -> None:
        """Tracks ``ids`` are visible at ``xy`` in frame ``t`` (arrays not modified afterwards)."""
        if len(ids):
            self._rows[t].append((ids, xy))

    def tracks(self) -> Tracks:
        xy = np.full((self.n, self.count, 2), np.nan, np.float32)
        visible = np.zeros((self.n, self.count), bool)
        for t in range(self.n):
            for ids, pos in self._rows[t]:
                xy[t, ids] = pos
                visible[t, ids] = True
            self._rows[t] = []
        return Tracks(xy, visible)


def _cached_flow(
    cache: dict | None, gray: list[np.ndarray], i: int, j: int, dis: cv2.DISOpticalFlow
) -> np.ndarray:
    if cache is not None and (i, j) in cache:
        return cache[(i, j)]
    flow = compute_flow(gray[i], gray[j], dis=dis)
    if cache is not None:
        cache[(i, j)] = flow
    return flow


def compute_tracks(
    frames: np.ndarray,
    cfg: TrackConfig | None = None,
    *,
    flows: dict[tuple[int, int], np.ndarray] | None = None,
    progress: bool = False,
) -> Tracks:
    """Dense point tracks over a clip.

    frames: [N, H, W, 3] uint8. Returns Tracks with xy [N, K, 2] float32 (continuous pixel
    coordinates, NaN outside a track's life) and visible [N, K] bool. A track is seeded at a grid
    point (frame 0, or an empty grid cell at a later window start) and lives until it is occluded,
    leaves the frame, or reaches ``cfg.max_length`` frames.

    flows: optional cache {(i, j): flow i->j [H, W, 2]}; flows between consecutive frames are
    taken from it when present and stored into it otherwise (estimate_depth reuses them).
    """
    cfg = cfg or TrackConfig()
    check_frames(frames)
    if cfg.window < 1:
        raise ValueError(f"TrackConfig.window must be >= 1, got {cfg.window}")
    n, h, w = frames.shape[:3]
    nx, ny = min(cfg.grid[0], w), min(cfg.grid[1], h)  # at most one query per pixel
    grid = grid_points(w, h, nx, ny)
    gray = [_gray(f) for f in frames]
    dis = make_dis(cfg.flow)
    store = _TrackStore(n)
    pos = _textured(grid, gray[0], cfg.min_texture)
    live = store.add(0, pos)
    anchor_t, anchor_pos, chain = 0, pos.copy(), None
    for t in tqdm(range(n - 1), desc="tracks", disable=not progress, leave=False):
        fwd = _cached_flow(flows, gray, t, t + 1, dis)
        bwd = _cached_flow(flows, gray, t + 1, t, dis)
        step = sample_flow(fwd, pos)
        new = pos + step
        back = sample_flow(bwd, new)
        fb = np.linalg.norm(step + back, axis=1)
        ok = fb < cfg.fb_abs + cfg.fb_rel * np.linalg.norm(step, axis=1)
        if cfg.anchor_refine and t + 1 - anchor_t > 1:
            chain = compose_flow(chain, fwd)
            direct = compute_flow(gray[anchor_t], gray[t + 1], cfg.flow, init=chain)
            refined = anchor_pos + sample_flow(direct, anchor_pos)
            agree = np.linalg.norm(
                refined - new, axis=1
            ) < cfg.refine_tol + cfg.fb_rel * np.linalg.norm(new - anchor_pos, axis=1)
            new = np.where(
                agree[:, None], refined, new
            )  # where the direct flow failed, keep the chain
            chain = direct
        elif cfg.anchor_refine:
            chain = fwd
        ok &= (new[:, 0] >= 0) & (new[:, 0] < w) & (new[:, 1] >= 0) & (new[:, 1] < h)
        if cfg.max_length is not None:
            ok &= (t + 1 - store.start[live]) < cfg.max_length
        live, pos, anchor_pos = live[ok], new[ok], anchor_pos[ok]
        store.put(t + 1, live, pos)
        if (t + 1) % cfg.window == 0:  # new window: re-anchor, and re-seed empty cells
            if cfg.reseed:
                occupied = np.zeros(nx * ny, bool)
                occupied[_cells(pos, w, h, nx, ny)] = True
                seeds = _textured(
                    grid[~occupied[_cells(grid, w, h, nx, ny)]], gray[t + 1], cfg.min_texture
                )
                if len(seeds):
                    live = np.concatenate([live, store.add(t + 1, seeds)])
                    pos = np.concatenate([pos, seeds])
            anchor_t, anchor_pos, chain = t + 1, pos.copy(), None
    return store.tracks()
