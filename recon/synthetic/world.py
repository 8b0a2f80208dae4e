"""Random synthetic worlds: a textured room with props, moving objects and a camera path.

World frame: OpenCV-like, x right, y down (the floor is the plane y = 0, "up" is -y), z forward.
Time ``t`` is the (continuous) frame index; motions are smooth functions of it, so sub-frame
times (motion blur) and ground-truth tracks come for free.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recon.synthetic.raycast import BOX, ELLIPSOID, Material, PoseFn, Primitive, cast, pixel_rays
from recon.synthetic.textures import random_texture

CAMERA_MOTIONS = ("static", "pan", "forward", "sideways", "orbit", "handheld", "follow")
TRANSLATING_MOTIONS = ("forward", "sideways", "orbit", "follow")
OBJECT_KINDS = ("box", "ellipsoid", "blob", "jelly", "walker", "quadruped", "car")
GROUNDED_KINDS = ("box", "jelly", "walker", "quadruped", "car")
DOWN = np.array([0.0, 1.0, 0.0])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def look_rotation(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """R_world_cam whose z axis is ``forward`` and whose y axis points down as far as possible."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(DOWN, z)
    x /= max(np.linalg.norm(x), 1e-9)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1) @ rot_z(roll)


def direction(yaw: float, pitch: float) -> np.ndarray:
    """Unit vector with heading ``yaw`` (about -y) and ``pitch`` (positive looks down)."""
    return np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])


def T_from(R_wc: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """T_cam_world [4, 4] of a camera with orientation R_world_cam at ``centre``."""
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ centre
    return T


def _smooth_noise(
    rng: np.random.Generator, dims: int, n_waves: int = 3
) -> Callable[[float], np.ndarray]:
    """A smooth random function of time with unit-ish amplitude per dimension (sum of sines)."""
    freq = rng.uniform(0.03, 0.35, (n_waves, dims))
    phase = rng.uniform(0, 2 * np.pi, (n_waves, dims))
    amp = rng.uniform(0.3, 1.0, (n_waves, dims)) / np.sqrt(n_waves)
    return lambda t: (amp * np.sin(2 * np.pi * freq * t + phase)).sum(axis=0)


@dataclass
class MovingObject:
    kind: str
    grounded: bool
    height: float  # world size (metres)
    root: Callable[
        [float], tuple[np.ndarray, np.ndarray]
    ]  # t -> (R [3, 3], position [3]) of its base
    footprint: float  # radius of its shadow on the floor
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class World:
    prims: list[Primitive]  # static primitives first, then those of moving objects
    objects: list[MovingObject]
    K: np.ndarray  # [3, 3]
    camera: Callable[[float], np.ndarray]  # t -> T_cam_world [4, 4]
    light: np.ndarray  # [3] unit vector towards the light
    ambient: float
    info: dict[str, Any]

    @property
    def static_prims(self) -> list[Primitive]:
        return [p for p in self.prims if p.obj < 0]

    @property
    def dynamic_prims(self) -> list[Primitive]:
        return [p for p in self.prims if p.obj >= 0]


def _material(rng: np.random.Generator, pixel_size: float, photo_prob: float) -> Material:
    """A random material whose texels look 0.3-1.5 pixels big where one pixel covers
    ``pixel_size``."""
    tex = random_texture(rng, photo_prob)
    texel = pixel_size * _log_uniform(rng, 0.3, 1.5)
    tint = rng.uniform(0.85, 1.15, 3).astype(np.float32)
    return Material(tex, texel, tint, (float(rng.uniform(0, 500)), float(rng.uniform(0, 500))))


def _static(A: np.ndarray, c: np.ndarray) -> PoseFn:
    A, c = np.asarray(A, float), np.asarray(c, float)
    return lambda t: (A, c)


def _attached(root: Callable[[float], tuple[np.ndarray, np.ndarray]], local: PoseFn) -> PoseFn:
    """Pose of a part given in its object's base frame."""

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        R, p = root(t)
        A, c = local(t)
        return R @ A, R @ c + p

    return pose


def _swing(pivot: np.ndarray, half: np.ndarray, amp: float, omega: float, phase: float) -> PoseFn:
    """A limb hanging from ``pivot`` (base frame) swinging about the x axis."""

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        R = rot_x(amp * np.sin(omega * t + phase))
        return R @ np.diag(half), pivot + R @ np.array([0.0, half[1], 0.0])

    return pose


def _deforming(
    half: np.ndarray,
    amp: np.ndarray,
    omega: np.ndarray,
    phase: np.ndarray,
    shear: float,
    grounded: bool,
) -> PoseFn:
    """A shape whose half sizes pulse and which shears sideways (non-rigid)."""

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        h = half * (1.0 + amp * np.sin(omega * t + phase))
        A = np.diag(h)
        A[0, 1] = shear * h[1] * np.sin(omega[0] * 0.7 * t + phase[1])
        A[2, 1] = shear * h[1] * np.cos(omega[2] * 0.6 * t + phase[2])
        return A, np.array([0.0, -h[1] if grounded else 0.0, 0.0])

    return pose


def _parts(
    kind: str, size: float, speed: float, rng: np.random.Generator, grounded: bool
) -> list[tuple[str, PoseFn, float]]:
    """Parts of an object in its base frame (origin at the floor point below it, z = heading).

    Returns (shape, local pose, texture scale) per part.
    """
    s = size
    if kind in ("box", "ellipsoid"):
        half = np.array([s / 2 * rng.uniform(0.4, 2.0), s / 2, s / 2 * rng.uniform(0.4, 2.0)])
        spin = rng.uniform(-0.08, 0.08)
        tumble = 0.0 if grounded else rng.uniform(-0.05, 0.05)
        y0 = -half[1] if grounded else 0.0

        def pose(
            t: float, half=half, spin=spin, tumble=tumble, y0=y0
        ) -> tuple[np.ndarray, np.ndarray]:
            return rot_y(spin * t) @ rot_x(tumble * t) @ np.diag(half), np.array([0.0, y0, 0.0])

        return [(BOX if kind == "box" else ELLIPSOID, pose, s)]
    if kind in ("blob", "jelly"):
        half = np.array([s / 2 * rng.uniform(0.5, 1.6), s / 2, s / 2 * rng.uniform(0.5, 1.6)])
        amp = rng.uniform(0.05, 0.3, 3)
        omega = 2 * np.pi * rng.uniform(0.02, 0.15, 3)
        pose = _deforming(
            half, amp, omega, rng.uniform(0, 2 * np.pi, 3), rng.uniform(0, 0.3), grounded
        )
        return [(ELLIPSOID if kind == "blob" else BOX, pose, s)]
    if kind == "walker":
        gait = speed / (0.5 * s) + rng.uniform(0.05, 0.2)  # swing rate (rad / frame)
        amp = rng.uniform(0.25, 0.6)
        parts = [
            (ELLIPSOID, _static(np.diag([0.14, 0.17, 0.09]) * s, [0, -0.62 * s, 0]), s),
            (ELLIPSOID, _static(np.eye(3) * 0.075 * s, [0, -0.88 * s, 0]), s / 3),
        ]
        for side in (-1, 1):
            parts.append(
                (
                    ELLIPSOID,
                    _swing(
                        np.array([side * 0.07 * s, -0.47 * s, 0]),
                        np.array([0.055, 0.235, 0.06]) * s,
                        amp,
                        gait,
                        0 if side > 0 else np.pi,
                    ),
                    s / 2,
                )
            )
            parts.append(
                (
                    ELLIPSOID,
                    _swing(
                        np.array([side * 0.19 * s, -0.76 * s, 0]),
                        np.array([0.04, 0.16, 0.045]) * s,
                        amp * 0.8,
                        gait,
                        np.pi if side > 0 else 0,
                    ),
                    s / 2,
                )
            )
        return parts
    if kind == "quadruped":
        gait = speed / (0.4 * s) + rng.uniform(0.05, 0.2)
        amp = rng.uniform(0.2, 0.5)
        parts = [
            (ELLIPSOID, _static(np.diag([0.17, 0.17, 0.45]) * s, [0, -0.65 * s, 0]), s),
            (ELLIPSOID, _static(np.diag([0.09, 0.1, 0.15]) * s, [0, -0.88 * s, 0.5 * s]), s / 2),
        ]
        for i, (sx, sz) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1))):
            pivot = np.array([sx * 0.11 * s, -0.56 * s, sz * 0.3 * s])
            phase = 0.0 if i in (0, 3) else np.pi
            parts.append(
                (
                    ELLIPSOID,
                    _swing(pivot, np.array([0.05, 0.28, 0.05]) * s, amp, gait, phase),
                    s / 2,
                )
            )
        return parts
    if kind == "car":
        u = s / 1.5  # car height s
        wheel_r = 0.33 * u
        spin = speed / wheel_r
        parts = [
            (BOX, _static(np.diag([0.9, 0.33, 2.0]) * u, [0, -0.66 * u, 0]), 2 * u),
            (BOX, _static(np.diag([0.8, 0.28, 1.1]) * u, [0, -1.27 * u, -0.2 * u]), 2 * u),
        ]
        for sx, sz in ((-1, -1), (1, -1), (-1, 1), (1, 1)):
            centre = np.array([sx * 0.92 * u, -wheel_r, sz * 1.3 * u])

            def wheel(t: float, centre=centre) -> tuple[np.ndarray, np.ndarray]:
                return rot_x(spin * t) @ np.diag([0.12 * u, wheel_r, wheel_r]), centre

            parts.append((ELLIPSOID, wheel, u))
        return parts
    raise ValueError(f"unknown object kind {kind!r}; choose from {OBJECT_KINDS}")


def _object_extent(kind: str, size: float) -> float:
    """Rough radius of an object around its base point (for clearance and shadows)."""
    return {"car": 1.6, "quadruped": 0.65}.get(kind, 0.75) * size


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _coarse_rays(
    K: np.ndarray, T: np.ndarray, width: int, height: int, margin: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre [3], world directions [M, 3] and pixel positions [M, 2] of a coarse grid of rays."""
    centre, dirs = pixel_rays(K, T, width, height)
    us = np.linspace(margin * width, (1 - margin) * width - 1, 24).astype(int)
    vs = np.linspace(margin * height, (1 - margin) * height - 1, 14).astype(int)
    uu, vv = np.meshgrid(us, vs)
    return (
        centre,
        dirs[:, vv.ravel(), uu.ravel()].T.astype(np.float64),
        np.stack([uu.ravel(), vv.ravel()], 1),
    )


def _camera_path(
    motion: str,
    rng: np.random.Generator,
    c0: np.ndarray,
    yaw: float,
    pitch: float,
    roll: float,
    speed_px: float,
    f: float,
    width: int,
    z_ref: float,
    follow: Callable[[float], np.ndarray] | None,
    jitter: float,
) -> tuple[Callable[[float], np.ndarray], dict[str, Any]]:
    """T_cam_world(tau) for time relative to the middle frame, and a description."""
    fwd = direction(yaw, pitch)
    right = np.cross(DOWN, fwd)
    right /= np.linalg.norm(right)
    flat = direction(yaw, 0.0)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    rot_noise, pos_noise = _smooth_noise(rng, 3), _smooth_noise(rng, 3)
    rot_amp = np.deg2rad(rng.uniform(0.05, 0.4)) * jitter  # handheld shake
    pos_amp = rng.uniform(0.002, 0.01) * z_ref * jitter
    info: dict[str, Any] = {"motion": motion, "speed_px": speed_px}
    if motion == "handheld":
        rot_amp, pos_amp = np.deg2rad(rng.uniform(0.2, 1.5)), rng.uniform(0.005, 0.03) * z_ref
    yaw_rate = tilt_rate = 0.0  # rad / frame
    velocity = np.zeros(3)  # world units / frame
    orbit_rate, target, offset = 0.0, c0, np.zeros(3)
    if motion == "pan":
        yaw_rate = sign * speed_px / f
        tilt_rate = yaw_rate * rng.uniform(-0.3, 0.3)
        info["omega_deg"] = float(np.rad2deg(yaw_rate))
    elif motion == "forward":
        velocity = sign * speed_px * z_ref / (width / 3) * flat
    elif motion == "sideways":
        velocity = sign * speed_px * z_ref / f * right
        yaw_rate = rng.uniform(-0.2, 0.2) * speed_px / f
    elif motion == "orbit":
        target = c0 + fwd * z_ref * rng.uniform(0.4, 0.9)
        radius = float(np.linalg.norm((c0 - target)[[0, 2]]))
        orbit_rate = sign * speed_px * z_ref / (f * max(radius, 1e-3))
        info["omega_deg"] = float(np.rad2deg(orbit_rate))
    elif motion == "follow":
        if follow is None:
            raise ValueError("camera motion 'follow' needs the followed object's path")
        offset = follow(0.0) - c0
    elif motion not in ("static", "handheld"):
        raise ValueError(f"unknown camera motion {motion!r}; choose from {CAMERA_MOTIONS}")
    info["velocity"] = velocity.tolist()

    def base(tau: float) -> tuple[np.ndarray, np.ndarray]:
        if motion == "orbit":
            c = target + rot_y(orbit_rate * tau) @ (c0 - target)
            return look_rotation(target - c, roll), c
        c = follow(tau) - offset if follow is not None else c0 + velocity * tau
        return look_rotation(direction(yaw + yaw_rate * tau, pitch + tilt_rate * tau), roll), c

    if motion == "static":
        rot_amp = pos_amp = 0.0

    @functools.lru_cache(maxsize=4096)
    def camera(tau: float) -> np.ndarray:
        R, c = base(tau)
        if rot_amp > 0:
            a = rot_amp * rot_noise(tau)
            R = R @ rot_x(a[0]) @ rot_y(a[1]) @ rot_z(a[2])
            c = c + pos_amp * pos_noise(tau)
        T = T_from(R, c)
        T.setflags(write=False)
        return T

    return camera, info


def _inside(p: np.ndarray, room: tuple[float, float, float, float], margin: float) -> bool:
    X, Hr, Zb, Zf = room
    return bool(
        abs(p[0]) < X - margin and -Hr + margin < p[1] < -0.05 and -Zf + margin < p[2] < Zb - margin
    )


def _object_root(
    X: np.ndarray, v: np.ndarray, acc: np.ndarray, heading_follows: bool, yaw0: float
) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    def root(tau: float) -> tuple[np.ndarray, np.ndarray]:
        vel = v + acc * tau
        yaw = (
            np.arctan2(vel[0], vel[2])
            if heading_follows and np.hypot(vel[0], vel[2]) > 1e-9
            else yaw0
        )
        return rot_y(yaw), X + v * tau + 0.5 * acc * tau * tau

    return root


def _place_object(
    rng: np.random.Generator,
    cfg: Any,
    index: int,
    K: np.ndarray,
    T: np.ndarray,
    static: list[Primitive],
    speed_world: float | None,
) -> tuple[MovingObject, list[Primitive]] | None:
    """A random moving object placed in view of camera T (at the middle frame, tau = 0)."""
    W, H = cfg.width, cfg.height
    f = float(K[0, 0])
    kind = cfg.object_kinds[int(rng.integers(len(cfg.object_kinds)))]
    if kind not in OBJECT_KINDS:
        raise ValueError(
            f"unknown object kind {kind!r} in object_kinds; choose from {OBJECT_KINDS}"
        )
    grounded = kind in GROUNDED_KINDS or speed_world is not None or rng.random() < 0.5
    size_frac = _log_uniform(rng, *cfg.object_size_range)
    speed_px = _log_uniform(rng, *cfg.object_speed_range)
    centre, rays, _ = _coarse_rays(K, T, W, H, margin=0.15)
    z, idx = cast(static, 0.0, centre, rays)
    hits = centre + z[:, None] * rays
    if grounded:
        floor = np.nonzero((idx == 0) & (hits[:, 1] > -1e-3) & (z > 1.0))[0]
        if len(floor) == 0:
            if kind not in ("box", "ellipsoid", "blob", "jelly"):
                return None
            grounded = False
        else:
            j = int(floor[rng.integers(len(floor))])
            X, depth = hits[j].copy(), float(z[j])
            X[1] = 0.0
    if not grounded:
        j = int(rng.integers(len(z)))
        depth = max(float(z[j]) * rng.uniform(0.25, 0.85), 0.8)
        X = centre + depth * rays[j]
    size = size_frac * H * depth / f
    if not grounded:
        X[1] = min(X[1], -0.5 * size - 0.01)
    v_mag = speed_world if speed_world is not None else speed_px * depth / f
    if speed_world is not None:  # followed: move across the view
        fwd = T[2, :3]
        a = (
            np.arctan2(fwd[0], fwd[2])
            + (np.pi / 2 if rng.random() < 0.5 else -np.pi / 2)
            + rng.uniform(-0.5, 0.5)
        )
        v = v_mag * np.array([np.sin(a), 0.0, np.cos(a)])
    elif grounded:
        a = rng.uniform(0, 2 * np.pi)
        v = v_mag * np.array([np.sin(a), 0.0, np.cos(a)])
    else:
        d = rng.normal(size=3) * np.array([1.0, 0.5, 1.0])
        v = v_mag * d / np.linalg.norm(d)
    acc = rng.normal(size=3) * 0.1 * v_mag / max(cfg.num_frames, 1)
    if grounded:
        acc[1] = 0.0
    root = _object_root(
        X, v, acc, kind in ("walker", "quadruped", "car"), rng.uniform(0, 2 * np.pi)
    )
    materials = [_material(rng, depth / f, cfg.photo_prob) for _ in range(int(rng.integers(1, 4)))]
    prims = []
    for shape, local, _ in _parts(kind, size, v_mag, rng, grounded):
        pose = _attached(root, local)
        mat = materials[int(rng.integers(len(materials)))]
        mat = Material(
            mat.texture,
            mat.texel,
            mat.tint,
            (float(rng.uniform(0, 500)), float(rng.uniform(0, 500))),
        )
        prims.append(
            Primitive(shape, pose, (mat,), np.linalg.norm(pose(0.0)[0], axis=0), obj=index)
        )
    info = {
        "kind": kind,
        "grounded": grounded,
        "size_frac": size_frac,
        "size": size,
        "depth": depth,
        "speed_px": float(v_mag * f / depth),
        "followed": speed_world is not None,
    }
    return MovingObject(kind, grounded, size, root, 0.6 * _object_extent(kind, size), info), prims


def _clear_of_camera(
    obj: MovingObject, camera: Callable[[float], np.ndarray], taus: np.ndarray
) -> bool:
    """The object keeps away from the camera centre at every time."""
    lift = np.array([0.0, -0.5 * obj.height if obj.grounded else 0.0, 0.0])
    radius = _object_extent(obj.kind, obj.height) + 0.3
    for tau in taus:
        cam = np.linalg.inv(camera(tau))[:3, 3]
        if np.linalg.norm(obj.root(tau)[1] + lift - cam) < radius:
            return False
    return True


def _props(
    rng: np.random.Generator,
    cfg: Any,
    f: float,
    c0: np.ndarray,
    yaw: float,
    cam_xz: np.ndarray,
    room: tuple[float, float, float, float],
) -> list[Primitive]:
    """Static boxes and rocks standing on the floor in view, away from the camera path."""
    X, _, Zb, _ = room
    hfov = np.arctan(cfg.width / 2 / f)
    props = []
    for _ in range(int(rng.integers(cfg.props_range[0], cfg.props_range[1] + 1))):
        for _try in range(10):
            a = yaw + rng.uniform(-1, 1) * hfov * 0.9
            d = _log_uniform(rng, 2.0, max(2.5, 0.9 * Zb))
            p = c0[[0, 2]] + d * np.array([np.sin(a), np.cos(a)])
            half = np.minimum(rng.uniform(0.15, 1.5, 3), 0.3 * d)
            half[1] = min(rng.uniform(0.15, 2.0), 0.4 * d)
            clearance = np.hypot(half[0], half[2]) + 0.4
            if (
                np.min(np.linalg.norm(cam_xz - p, axis=1)) > clearance
                and abs(p[0]) < X
                and p[1] < Zb
            ):
                break
        else:
            continue
        box = rng.random() < 0.6
        y = -half[1] if box else -half[1] * rng.uniform(0.5, 1.0)
        A = rot_y(rng.uniform(0, 2 * np.pi)) @ np.diag(half)
        mat = _material(rng, d / f, cfg.photo_prob)
        props.append(
            Primitive(BOX if box else ELLIPSOID, _static(A, [p[0], y, p[1]]), (mat,), half.copy())
        )
    return props


def _shifted(pose: PoseFn, t_mid: float) -> PoseFn:
    return lambda t: pose(t - t_mid)


def _draw_room_and_start(rng: np.random.Generator, cfg: Any) -> tuple[tuple, np.ndarray, tuple]:
    """The room (half width, height, front, back), the intrinsics K and the camera's first
    position and angles (yaw, pitch, roll)."""
    W, H = cfg.width, cfg.height
    X, Hr = rng.uniform(3, 20), rng.uniform(3, 12)
    Zb, Zf = _log_uniform(rng, 5, 60), rng.uniform(3, 20)
    f = _log_uniform(rng, *cfg.focal_range) * W
    K = np.array(
        [
            [f, 0, W / 2 + rng.uniform(-0.02, 0.02) * W],
            [0, f, H / 2 + rng.uniform(-0.02, 0.02) * H],
            [0, 0, 1],
        ]
    )
    c0 = np.array(
        [
            rng.uniform(-0.3, 0.3) * X,
            -rng.uniform(0.4, min(2.5, Hr - 0.5)),
            -rng.uniform(0, 0.3) * Zf,
        ]
    )
    angles = (rng.uniform(-0.4, 0.4), rng.uniform(-0.1, 0.45), rng.uniform(-0.08, 0.08))
    return (X, Hr, Zb, Zf), K, (c0, angles)


def _draw_motion_and_count(rng: np.random.Generator, cfg: Any) -> tuple[str, int]:
    """The camera motion (drawn when 'random') and the number of moving objects, checked."""
    motion = cfg.camera_motion
    if motion == "random":
        motion = CAMERA_MOTIONS[int(rng.integers(len(CAMERA_MOTIONS)))]
    if motion not in CAMERA_MOTIONS:
        raise ValueError(
            f"unknown camera_motion {motion!r}; choose from {CAMERA_MOTIONS} or 'random'"
        )
    n_obj = (
        cfg.num_objects
        if cfg.num_objects is not None
        else int(rng.integers(cfg.object_count[0], cfg.object_count[1] + 1))
    )
    if n_obj < 0:
        raise ValueError(f"num_objects must be >= 0, got {n_obj}")
    if motion == "follow" and n_obj < 1:
        raise ValueError(
            "camera_motion='follow' needs num_objects >= 1 (the camera follows object 0)"
        )
    return motion, n_obj


def _room_box(
    rng: np.random.Generator, cfg: Any, room: tuple, K: np.ndarray, T0: np.ndarray, c0: np.ndarray
) -> tuple[Primitive, float]:
    """The room as a box seen from inside, its faces textured for their viewing distance, and
    the reference depth (0.7 x the median depth of the first view)."""
    X, Hr, Zb, Zf = room
    f = float(K[0, 0])  # a Python float, as drawn: NumPy scalars would promote float32 math
    half_room = np.array([X, Hr / 2, (Zb + Zf) / 2])
    room_pose = _static(np.diag(half_room), [0, -Hr / 2, (Zb - Zf) / 2])
    centre, rays, _ = _coarse_rays(K, T0, cfg.width, cfg.height)
    z_room, _ = cast([Primitive(BOX, room_pose, (), half_room, inside=True)], 0.0, centre, rays)
    z_ref = float(np.median(z_room)) * 0.7
    # faces: left, right, ceiling, floor, behind, ahead; texel size from their viewing distance
    distances = [X + c0[0], X - c0[0], Hr + c0[1], z_ref, Zf + c0[2], Zb - c0[2]]
    materials = tuple(
        _material(rng, max(dist, 0.5 * z_ref) / f, cfg.photo_prob) for dist in distances
    )
    return Primitive(BOX, room_pose, materials, half_room, inside=True), z_ref


def build_world(rng: np.random.Generator, cfg: Any) -> World:
    """A random world for ``cfg`` (a SyntheticConfig); every random choice comes from ``rng``."""
    W, N = cfg.width, cfg.num_frames
    t_mid = (N - 1) / 2
    taus = np.linspace(-t_mid - 0.5, t_mid + 0.5, 2 * N + 2)
    room, K, (c0, (yaw, pitch, roll)) = _draw_room_and_start(rng, cfg)
    f = float(K[0, 0])  # a Python float, as drawn: NumPy scalars would promote float32 math
    motion, n_obj = _draw_motion_and_count(rng, cfg)
    T0 = T_from(look_rotation(direction(yaw, pitch), roll), c0)
    box, z_ref = _room_box(rng, cfg, room, K, T0, c0)
    static = [box]
    cam_speed = _log_uniform(rng, *cfg.camera_speed_range)
    jitter = 1.0 if rng.random() < cfg.jitter_prob else 0.0

    # a camera path that stays inside the room (slower each try)
    objects: list[MovingObject] = []
    dyn: list[Primitive] = []
    for _ in range(8):
        follow = None
        if motion == "follow":  # the camera moves with object 0, so that object is placed first
            placed = _place_object(rng, cfg, 0, K, T0, static, cam_speed * z_ref / f)
            if placed is None:
                continue
            objects, dyn = [placed[0]], list(placed[1])
            follow = placed[0].root
        follow_fn = None if follow is None else (lambda tau, r=follow: r(tau)[1])
        camera, cam_info = _camera_path(
            motion, rng, c0, yaw, pitch, roll, cam_speed, f, W, z_ref, follow_fn, jitter
        )
        if all(_inside(np.linalg.inv(camera(tau))[:3, 3], room, 0.3) for tau in taus):
            break
        cam_speed *= 0.5
    else:
        raise RuntimeError(f"no camera path of kind {motion!r} fits in the room; try another seed")
    cam_xz = np.array([np.linalg.inv(camera(tau))[[0, 2], 3] for tau in taus])
    static.extend(_props(rng, cfg, f, c0, yaw, cam_xz, room))
    for _slot in range(len(objects), n_obj):
        for _ in range(8):
            # numbered by position in info["objects"] (an object that fits nowhere is skipped)
            placed = _place_object(rng, cfg, len(objects), K, camera(0.0), static, None)
            if placed is not None and _clear_of_camera(placed[0], camera, taus):
                objects.append(placed[0])
                dyn.extend(placed[1])
                break
    prims = static + dyn
    for p in prims:
        p.pose = _shifted(p.pose, t_mid)
    for o in objects:
        o.root = _shifted(o.root, t_mid)
    light = np.array([rng.uniform(-1, 1), -rng.uniform(0.5, 1.5), rng.uniform(-1, 1)])
    X, Hr, Zb, Zf = room
    info = {
        "camera": {**cam_info, "motion": motion, "focal_over_width": f / W, "speed_px": cam_speed},
        "room": {"half_width": X, "height": Hr, "front": Zb, "back": Zf},
        "objects": [o.info for o in objects],
        "num_props": len(static) - 1,
    }
    return World(
        prims,
        objects,
        K,
        _shifted(camera, t_mid),
        light / np.linalg.norm(light),
        float(rng.uniform(0.35, 0.7)),
        info,
    )
