"""Synthetic dynamic clips with exact ground truth: make_clip(seed) and write_clip(clip, folder).

A clip is rendered from a random world (see world.py): per frame the static world and the moving
objects are ray cast separately and composited by depth, which gives the frame, its depth, the
dynamic mask and the static-only render of the same view (the true background) in one pass.
Camera effects (exposure drift, vignetting, lens blur, motion blur, sensor noise, JPEG) are
applied to the frames; the static renders get the same exposure, vignetting and lens blur but no
noise, motion blur, shadows or compression, so they are the clean target for reconstruction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from common.atomic import atomic_dir, atomic_save_npz, atomic_write_image, atomic_write_json
from recon.projection import backproject, project
from recon.synthetic.raycast import Primitive, cast, cast_image, local_points, pixel_rays, surface
from recon.synthetic.textures import sample
from recon.synthetic.world import CAMERA_MOTIONS, OBJECT_KINDS, World, build_world
from recon.tracks import grid_points
from recon.types import Cameras, Tracks, Video


@dataclass
class SyntheticConfig:
    width: int = 427
    height: int = 240
    num_frames: int = 10
    camera_motion: str = "random"  # one of CAMERA_MOTIONS, or "random"
    num_objects: int | None = None  # None: random in object_count
    object_count: tuple[int, int] = (1, 4)
    object_kinds: tuple[str, ...] = OBJECT_KINDS
    focal_range: tuple[float, float] = (0.5, 2.0)  # focal length / image width
    object_size_range: tuple[float, float] = (0.08, 0.9)  # apparent object height / image height
    object_speed_range: tuple[float, float] = (0.2, 12.0)  # object speed, pixels per frame
    camera_speed_range: tuple[float, float] = (0.5, 8.0)  # background motion, pixels per frame
    props_range: tuple[int, int] = (2, 6)  # static boxes and rocks
    photo_prob: float = 0.5  # chance a surface gets a photograph rather than a procedural texture
    jitter_prob: float = 0.4  # chance of a little handheld shake on top of any camera motion
    exposure_max: float = 0.15  # amplitude of the log-exposure drift over the clip
    vignette_max: float = 0.3
    noise_max: float = 0.02  # sensor noise standard deviation (of 1.0)
    blur_range: tuple[float, float] = (0.3, 0.8)  # lens blur sigma, pixels
    motion_blur_prob: float = 0.1
    motion_blur_samples: int = 3
    jpeg_prob: float = 0.4
    jpeg_quality: tuple[int, int] = (70, 95)
    shadow_prob: float = 0.5  # soft shadows of grounded objects on the floor (not in the masks)
    track_grid: tuple[int, int] = (40, 24)  # ground-truth tracks: query grid in frame 0 (nx, ny)


@dataclass
class SyntheticClip:
    video: Video  # frames + names + gt_masks (True = pixel on a moving object)
    cameras: Cameras  # ground-truth K and T_cam_world; info["motion"] names the camera motion
    depth: np.ndarray  # [N, H, W] float32 z-depth of the rendered frame
    static_frames: np.ndarray  # [N, H, W, 3] uint8, the same views without the moving objects
    static_depth: np.ndarray  # [N, H, W] float32
    tracks: Tracks  # ground-truth tracks of the query grid in frame 0
    track_dynamic: np.ndarray  # [K] bool, the track lies on a moving object
    info: dict[str, Any]
    world: World | None = field(default=None, repr=False, compare=False)

    def never_seen(self, depth_tol: float = 0.03) -> np.ndarray:
        """[N, H, W] bool: background pixels that no frame of the clip shows.

        A pixel under a moving object in frame i hides a point of the static world (its
        ``static_depth``). That point is seen in frame j when it projects inside frame j onto a
        pixel that no moving object covers and whose static depth agrees with it within
        ``depth_tol`` (relative; else static geometry occludes it). A point that no frame sees
        cannot be reconstructed from the clip by any method.
        """

        N, H, W = self.static_depth.shape
        masks = self.video.gt_masks
        out = np.zeros((N, H, W), bool)
        if masks is None:
            return out
        K, T = self.cameras.K, self.cameras.T_cam_world
        for i in range(N):
            ys, xs = np.nonzero(masks[i])
            if len(ys) == 0:
                continue
            X = backproject(self.static_depth[i], K[i], T[i], xs, ys)  # the hidden world points
            seen = np.zeros(len(X), bool)
            for j in range(N):
                if j == i:
                    continue
                pc, _, _, u, v, inside = project(X, K[j], T[j], W, H)
                rows = np.nonzero(inside & ~seen)[0]
                zj, ui, vi = pc[rows, 2], u[rows], v[rows]
                seen[rows] = ~masks[j, vi, ui] & (
                    np.abs(self.static_depth[j, vi, ui] - zj) <= depth_tol * zj
                )
            out[i, ys[~seen], xs[~seen]] = True
        return out

    def gt_tracks(self, queries: np.ndarray) -> tuple[Tracks, np.ndarray]:
        """Ground-truth tracks of arbitrary query points.

        queries: [K, 3] (frame index, x, y) in continuous pixel coordinates (pixel centres at
        +0.5). Returns (Tracks with xy [N, K, 2] and visible [N, K], dynamic [K] bool).
        """
        if self.world is None:
            raise ValueError(
                "this clip has no world attached (loaded from disk?); tracks cannot be queried"
            )
        queries = np.asarray(queries, np.float64)
        if queries.ndim != 2 or queries.shape[1] != 3:
            raise ValueError(f"queries must be [K, 3] (frame, x, y), got {queries.shape}")
        tracks, obj = _track(self.world, self.cameras, queries)
        return tracks, obj >= 0

    def object_static_fit(self, step: int = 4, min_share: float = 0.5) -> list[float | None]:
        """Per moving object, how far its motion is from that of a static point (pixels).

        Exact tracks of a grid of pixels (every ``step``-th) in the middle frame, those visible in
        at least ``min_share`` of the frames; for each, the RMS error of the static point that
        explains it best under the true cameras (:func:`recon.pose_checks.static_point_residual`);
        the median over the object's tracks, None for an object with fewer than 5 such tracks.
        A value near the tracker's own error means that the object's motion over the clip matches
        a static point at another depth: no method that relies on geometry alone can tell it
        from the static scene.
        """
        from recon.pose_checks import static_point_residual

        if self.world is None:
            raise ValueError("this clip has no world attached (loaded from disk?)")
        n, H, W = self.depth.shape
        ys, xs = np.mgrid[step // 2 : H : step, step // 2 : W : step]
        queries = np.stack([np.full(xs.size, n // 2), xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
        tracks, obj = _track(self.world, self.cameras, queries.astype(np.float64))
        keep = tracks.visible.sum(0) >= max(2, int(np.ceil(min_share * n)))
        near = (
            float(np.percentile(self.depth[self.depth > 0], 1)) if (self.depth > 0).any() else 1.0
        )
        rms = static_point_residual(
            tracks.xy[:, keep],
            tracks.visible[:, keep],
            self.cameras.K,
            self.cameras.T_cam_world,
            min_depth=0.5 * near,
        )
        out: list[float | None] = []
        for i in range(len(self.info.get("objects", []))):
            r = rms[obj[keep] == i]
            out.append(round(float(np.median(r)), 3) if len(r) >= 5 else None)
        return out


def _check(cfg: SyntheticConfig) -> None:
    if cfg.width < 16 or cfg.height < 16:
        raise ValueError(
            f"SyntheticConfig: width/height must be >= 16, got {cfg.width}x{cfg.height}"
        )
    if cfg.num_frames < 1:
        raise ValueError(f"SyntheticConfig: num_frames must be >= 1, got {cfg.num_frames}")
    if cfg.camera_motion != "random" and cfg.camera_motion not in CAMERA_MOTIONS:
        raise ValueError(
            f"SyntheticConfig: camera_motion {cfg.camera_motion!r} "
            f"is not 'random' or one of {CAMERA_MOTIONS}"
        )
    for name in (
        "object_count",
        "focal_range",
        "object_size_range",
        "object_speed_range",
        "camera_speed_range",
        "props_range",
        "blur_range",
        "jpeg_quality",
    ):
        lo, hi = getattr(cfg, name)
        if lo > hi or lo < 0:
            raise ValueError(
                f"SyntheticConfig: {name} must be (low, high) with 0 <= low <= high, got {(lo, hi)}"
            )
    bad = [k for k in cfg.object_kinds if k not in OBJECT_KINDS]
    if bad or not cfg.object_kinds:
        raise ValueError(
            f"SyntheticConfig: object_kinds {bad or '()'} invalid; choose from {OBJECT_KINDS}"
        )


def _shade(
    prims: list[Primitive],
    index: np.ndarray,
    depth: np.ndarray,
    t: float,
    centre: np.ndarray,
    dirs: np.ndarray,
    f: float,
    light: np.ndarray,
    ambient: float,
    out: np.ndarray,
) -> np.ndarray:
    """Write the colour of every pixel whose index >= 0 into ``out`` [H*W, 3]; returns face ids
    [H*W]."""
    flat_idx, flat_depth = index.ravel(), depth.ravel()
    flat_dirs = dirs.reshape(3, -1)
    faces = np.full(flat_idx.shape, -1, np.int8)
    order = np.argsort(flat_idx.astype(np.int16), kind="stable")  # radix sort of small ints
    counts = np.bincount(flat_idx + 1, minlength=len(prims) + 1)
    starts = np.concatenate([[0], np.cumsum(counts)])
    lx, ly, lz = (float(v) for v in light)
    for i, prim in enumerate(prims):
        sel = order[starts[i + 1] : starts[i + 2]]
        if len(sel) == 0:
            continue
        d = tuple(np.take(flat_dirs[k], sel) for k in range(3))
        z = np.take(flat_depth, sel)
        s = surface(prim, t, centre, d, z)
        faces[sel] = s.face
        nx, ny, nz = s.normal
        cos = np.abs(nx * d[0] + ny * d[1] + nz * d[2]) / np.sqrt(
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        )
        log_footprint = np.log2(
            z / (f * np.sqrt(np.maximum(cos, 0.05)))
        )  # pixel size on the surface
        light_term = ambient + (1 - ambient) * np.maximum(nx * lx + ny * ly + nz * lz, 0)
        for m, mat in enumerate(prim.materials):
            if len(prim.materials) == 1:
                part, rows = slice(None), sel
            else:
                part = np.nonzero(s.face == m)[0]
                if len(part) == 0:
                    continue
                rows = sel[part]
            lod = log_footprint[part] - float(np.log2(mat.texel))  # clipped at 0 by sample()
            inv = 1.0 / mat.texel
            u = s.uv[0][part] * inv + mat.offset[0]
            v = s.uv[1][part] * inv + mat.offset[1]
            rgb = sample(mat.texture, u, v, lod)
            rgb *= light_term[part, None]
            rgb *= mat.tint
            out[rows] = rgb
    return faces


def _render(
    world: World, t: float, T: np.ndarray, width: int, height: int, shadow: float
) -> dict[str, np.ndarray]:
    """Render the view T at time t: linear colour with and without moving objects, depth, mask."""
    K, f = world.K, float(world.K[0, 0])
    static, dynamic = world.static_prims, world.dynamic_prims
    centre, dirs = pixel_rays(K, T, width, height)
    z_s, i_s = cast_image(static, t, K, T, centre, dirs)
    z_d, i_d = cast_image(dynamic, t, K, T, centre, dirs)
    mask = z_d < z_s
    static_rgb = np.zeros((height * width, 3), np.float32)
    faces = _shade(static, i_s, z_s, t, centre, dirs, f, world.light, world.ambient, static_rgb)
    rgb = static_rgb.copy()
    if shadow > 0 and world.objects:
        floor = (i_s.ravel() == 0) & (faces == 3)
        pts = centre[[0, 2]] + z_s.ravel()[floor, None] * dirs.reshape(3, -1)[[0, 2]][:, floor].T
        dark = np.ones(len(pts), np.float32)
        for obj in world.objects:
            if obj.grounded:
                p = obj.root(t)[1][[0, 2]]
                d2 = ((pts - p) ** 2).sum(axis=1) / (obj.footprint**2)
                dark *= 1 - shadow * np.exp(-0.5 * d2).astype(np.float32)
        rgb[np.nonzero(floor)[0]] *= dark[:, None]
    i_d_masked = np.where(mask, i_d, -1)
    _shade(dynamic, i_d_masked, z_d, t, centre, dirs, f, world.light, world.ambient, rgb)
    depth = np.where(mask, z_d, z_s)
    return {
        "rgb": rgb.reshape(height, width, 3),
        "static_rgb": static_rgb.reshape(height, width, 3),
        "depth": depth.astype(np.float32),
        "static_depth": z_s.astype(np.float32),
        "mask": mask,
    }


def _track(world: World, cameras: Cameras, queries: np.ndarray) -> tuple[Tracks, np.ndarray]:
    """Exact tracks of query points (frame, x, y): project the hit surface point into every view.

    Returns the tracks and, per query, the index of the moving object it lies on (-1: static)."""
    n, k = len(cameras), len(queries)
    Kinv = np.linalg.inv(world.K)
    prim_of = np.full(k, -1, np.int64)
    local = np.zeros((k, 3))
    for fq in np.unique(queries[:, 0]):
        rows = np.nonzero(queries[:, 0] == fq)[0]
        T = cameras.T_cam_world[int(fq)]
        R_wc = T[:3, :3].T
        centre = -R_wc @ T[:3, 3]
        pix = np.concatenate([queries[rows, 1:], np.ones((len(rows), 1))], axis=1)
        dirs = pix @ Kinv.T @ R_wc.T
        t_hit, idx = cast(world.prims, float(fq), centre, dirs)
        for i in np.unique(idx):
            sel = rows[idx == i]
            d = tuple(dirs[idx == i, k] for k in range(3))
            local[sel] = np.stack(
                local_points(world.prims[i], float(fq), centre, d, t_hit[idx == i]), axis=1
            )
            prim_of[sel] = i
    xy = np.full((n, k, 2), np.nan, np.float64)
    visible = np.zeros((n, k), bool)
    for t in range(n):
        X = np.zeros((k, 3))
        for i in np.unique(prim_of):
            sel = prim_of == i
            A, c = world.prims[i].pose(float(t))
            X[sel] = local[sel] @ A.T + c
        T = cameras.T_cam_world[t]
        Xc = X @ T[:3, :3].T + T[:3, 3]
        z = Xc[:, 2]
        front = z > 1e-6
        proj = Xc[front] @ world.K.T
        xy[t, front] = proj[:, :2] / proj[:, 2:3]
        u, v = xy[t, :, 0], xy[t, :, 1]
        inside = front & (u >= 0) & (u < cameras.width) & (v >= 0) & (v < cameras.height)
        rows = np.nonzero(inside)[0]
        if len(rows):
            R_wc = T[:3, :3].T
            centre = -R_wc @ T[:3, 3]
            dirs = np.concatenate([xy[t, rows], np.ones((len(rows), 1))], axis=1) @ Kinv.T @ R_wc.T
            t_hit, idx = cast(world.prims, float(t), centre, dirs)
            visible[t, rows] = (idx == prim_of[rows]) & (
                np.abs(t_hit - z[rows]) <= 1e-5 * z[rows] + 1e-7
            )
    obj = np.array([world.prims[i].obj for i in prim_of], np.int64)
    return Tracks(xy.astype(np.float32), visible), obj


def _effects(rng: np.random.Generator, cfg: SyntheticConfig) -> dict[str, Any]:
    n = cfg.num_frames
    return {
        "exposure_amp": float(rng.uniform(0, cfg.exposure_max)),
        "exposure_period": float(rng.uniform(0.5, 3.0) * max(n, 2)),
        "exposure_phase": float(rng.uniform(0, 2 * np.pi)),
        "vignette": float(rng.uniform(0, cfg.vignette_max)),
        "blur_sigma": float(rng.uniform(*cfg.blur_range)),
        "noise_sigma": float(rng.uniform(0, cfg.noise_max)),
        "motion_blur": bool(rng.random() < cfg.motion_blur_prob),
        "shutter": float(rng.uniform(0.3, 1.0)),
        "jpeg_quality": int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        if rng.random() < cfg.jpeg_prob
        else 0,
        "shadow": float(rng.uniform(0.25, 0.6)) if rng.random() < cfg.shadow_prob else 0.0,
    }


def _finish(rgb: np.ndarray, gain: float, vignette: np.ndarray, blur: float) -> np.ndarray:
    img = rgb * (gain * vignette)[..., None]
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return img


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def make_clip(
    seed: int, cfg: SyntheticConfig | None = None, *, progress: bool = False, **overrides: Any
) -> SyntheticClip:
    """Render a random dynamic clip with exact ground truth, deterministic in ``seed``.

    ``overrides`` replace fields of ``cfg`` (e.g. ``make_clip(3, camera_motion="pan",
    num_objects=2)``). Frames are [N, H, W, 3] uint8 with H, W = cfg.height, cfg.width.
    """
    cfg = cfg or SyntheticConfig()
    if overrides:
        names = {f.name for f in dataclasses.fields(SyntheticConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"make_clip: unknown option(s) {unknown}; valid: {sorted(names)}")
        cfg = dataclasses.replace(cfg, **overrides)
    _check(cfg)
    rng = np.random.default_rng(seed)
    world = build_world(rng, cfg)
    fx = _effects(rng, cfg)
    W, H, N = cfg.width, cfg.height, cfg.num_frames
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx + 0.5 - W / 2) ** 2 + (yy + 0.5 - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    vignette = (1 - fx["vignette"] * r2).astype(np.float32)
    T_all = np.stack([world.camera(float(t)) for t in range(N)])
    frames = np.zeros((N, H, W, 3), np.uint8)
    static_frames = np.zeros_like(frames)
    depth = np.zeros((N, H, W), np.float32)
    static_depth = np.zeros_like(depth)
    masks = np.zeros((N, H, W), bool)
    for t in tqdm(range(N), desc="synthetic frames", disable=not progress, leave=False):
        gain = float(
            np.exp(
                fx["exposure_amp"]
                * np.sin(2 * np.pi * t / fx["exposure_period"] + fx["exposure_phase"])
            )
        )
        out = _render(world, float(t), T_all[t], W, H, fx["shadow"])
        rgb = out["rgb"]
        if fx["motion_blur"] and cfg.motion_blur_samples > 1:
            offsets = fx["shutter"] * (np.linspace(0, 1, cfg.motion_blur_samples) - 0.5)
            subs = [
                _render(world, t + dt, world.camera(t + dt), W, H, fx["shadow"])["rgb"]
                for dt in offsets
                if dt != 0
            ]
            rgb = (rgb + sum(subs)) / (1 + len(subs))
        img = _finish(rgb, gain, vignette, fx["blur_sigma"])
        if fx["noise_sigma"] > 0:
            img = img + fx["noise_sigma"] * rng.standard_normal(img.shape, dtype=np.float32)
        frame = _to_uint8(img)
        if fx["jpeg_quality"]:
            _, buf = cv2.imencode(
                ".jpg", frame[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, fx["jpeg_quality"]]
            )
            frame = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
        frames[t] = frame
        static_frames[t] = _to_uint8(_finish(out["static_rgb"], gain, vignette, fx["blur_sigma"]))
        depth[t], static_depth[t], masks[t] = out["depth"], out["static_depth"], out["mask"]
    names = [f"{i:05d}.png" for i in range(N)]
    info = {
        "seed": seed,
        "source": "synthetic",
        "motion": world.info["camera"]["motion"],
        **world.info,
        "effects": fx,
        "config": dataclasses.asdict(cfg),
    }
    cameras = Cameras(
        np.repeat(world.K[None], N, axis=0),
        T_all,
        W,
        H,
        list(names),
        {"source": "synthetic", "seed": seed, "motion": world.info["camera"]["motion"]},
    )
    grid = grid_points(W, H, *cfg.track_grid)
    queries = np.concatenate([np.zeros((len(grid), 1)), grid], axis=1)
    clip = SyntheticClip(
        Video(frames, names, masks, f"synthetic:{seed}"),
        cameras,
        depth,
        static_frames,
        static_depth,
        Tracks(np.zeros((N, 0, 2), np.float32), np.zeros((N, 0), bool)),
        np.zeros(0, bool),
        info,
        world,
    )
    clip.tracks, clip.track_dynamic = clip.gt_tracks(queries)
    return clip


def write_clip(clip: SyntheticClip, out_dir: str | Path) -> Path:
    """Write a clip as a scene folder the apps can read, with its ground truth beside it.

    Layout: images/00000.png ..., masks/00000.png (255 = dynamic), and gt/ with cameras.json,
    depth.npz (depth, static_depth), tracks.npz (xy, visible, dynamic), static/00000.png and
    info.json. The folder is written atomically (it replaces an existing one).
    """
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        for name, frame, mask, static in zip(
            clip.video.names, clip.video.frames, clip.video.gt_masks, clip.static_frames
        ):
            stem = Path(name).stem
            atomic_write_image(tmp / "images" / f"{stem}.png", frame)
            atomic_write_image(tmp / "masks" / f"{stem}.png", mask)
            atomic_write_image(tmp / "gt" / "static" / f"{stem}.png", static)
        clip.cameras.save(tmp / "gt" / "cameras.json")
        atomic_save_npz(tmp / "gt" / "depth.npz", depth=clip.depth, static_depth=clip.static_depth)
        atomic_save_npz(
            tmp / "gt" / "tracks.npz",
            xy=clip.tracks.xy,
            visible=clip.tracks.visible,
            dynamic=clip.track_dynamic,
        )
        atomic_write_json(tmp / "gt" / "info.json", clip.info)
    return out_dir
