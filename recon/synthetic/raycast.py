"""Analytic ray casting of boxes and ellipsoids that move and deform over time.

Every primitive is a unit shape (the cube [-1, 1]^3 or the unit sphere) in local coordinates,
placed in the world by an affine map that depends on time: ``X = A(t) @ p + c(t)``. A rigid
motion has ``A = R @ diag(half sizes)``; a deforming one lets ``A`` stretch and shear. A surface
point keeps its local coordinates ``p`` for all time, which is what makes textures stick to the
surface and gives exact ground-truth tracks.

Rays are given per pixel with a direction whose camera-z component is 1, so the ray parameter
of a hit *is* the z-depth in that camera.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from recon.synthetic.textures import Texture

BOX, ELLIPSOID = "box", "ellipsoid"
PoseFn = Callable[[float], tuple[np.ndarray, np.ndarray]]  # t -> (A [3, 3], c [3])


@dataclass
class Material:
    texture: Texture
    texel: float  # world units per texel (texture scale)
    tint: np.ndarray  # [3] colour multiplier
    offset: tuple[float, float] = (0.0, 0.0)  # texel offset, so repeated textures differ


@dataclass
class Primitive:
    shape: str  # BOX or ELLIPSOID
    pose: PoseFn  # local unit shape -> world at time t
    materials: tuple[Material, ...]  # one, or one per box face (face id = 2 * axis + (side > 0))
    rest_scale: (
        np.ndarray
    )  # [3] world size of a local unit along each axis, for texture coordinates
    obj: int = -1  # index of the moving object it belongs to, -1 = static world
    inside: bool = False  # seen from inside (the room enclosing the scene)


def _local(
    A: np.ndarray, c: np.ndarray, origin: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Ray origin [3] and directions (3 arrays of any shape) in the primitive's local frame."""
    M = np.linalg.inv(A)
    o = M @ (origin - c)
    m = [[float(v) for v in row] for row in M]  # Python floats keep the dtype of d
    return o, tuple(m[r][0] * d[0] + m[r][1] * d[1] + m[r][2] * d[2] for r in range(3))


def intersect(
    shape: str, inside: bool, o: np.ndarray, d: tuple[np.ndarray, ...], near: float
) -> np.ndarray:
    """Ray parameter of the first hit in front of ``near`` (inf if none), in local coordinates.

    o: [3] ray origin; d: 3 arrays (x, y, z components) of the same shape. Returns that shape.
    """
    ox, oy, oz = (float(v) for v in o)
    dx, dy, dz = d
    if shape == ELLIPSOID:
        a = dx * dx + dy * dy + dz * dz
        b = 2.0 * (ox * dx + oy * dy + oz * dz)
        cc = ox * ox + oy * oy + oz * oz - 1.0
        disc = b * b - 4.0 * cc * a
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        return np.where((disc >= 0) & (t > near), t, np.inf)
    lo = hi = None
    for oc, dc in zip((ox, oy, oz), d):
        inv = 1.0 / np.where(np.abs(dc) < 1e-12, 1e-12, dc)
        ta, tb = (-1.0 - oc) * inv, (1.0 - oc) * inv
        near_t, far_t = np.minimum(ta, tb), np.maximum(ta, tb)
        lo = near_t if lo is None else np.maximum(lo, near_t)
        hi = far_t if hi is None else np.minimum(hi, far_t)
    if inside:
        return np.where(hi > near, hi, np.inf)
    return np.where((lo > near) & (lo <= hi), lo, np.inf)


def _components(dirs: np.ndarray) -> tuple[np.ndarray, ...]:
    return dirs[..., 0], dirs[..., 1], dirs[..., 2]


def cast(
    prims: list[Primitive], time: float, origin: np.ndarray, dirs: np.ndarray, near: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit among ``prims`` for rays from ``origin`` [3] along ``dirs`` [M, 3].

    Returns (t [M], index [M] int32, -1 where nothing is hit).
    """
    best = np.full(len(dirs), np.inf, dirs.dtype)
    index = np.full(len(dirs), -1, np.int32)
    comps = _components(dirs)
    for i, prim in enumerate(prims):
        A, c = prim.pose(time)
        o, d = _local(A, c, origin, comps)
        t = intersect(prim.shape, prim.inside, o, d, near)
        closer = t < best
        best[closer] = t[closer]
        index[closer] = i
    return best, index


def _screen_box(
    A: np.ndarray,
    c: np.ndarray,
    shape: str,
    K: np.ndarray,
    T_cam_world: np.ndarray,
    width: int,
    height: int,
    near: float,
) -> tuple[int, int, int, int] | None:
    """Conservative pixel rectangle (u0, u1, v0, v1) covering the primitive, or None if unseen."""
    cols = np.linalg.norm(A, axis=0)
    r = float(cols.sum()) if shape == BOX else float(np.sqrt((cols**2).sum()))
    x, y, z = T_cam_world[:3, :3] @ c + T_cam_world[:3, 3]
    if z + r <= near:
        return None
    if z - r <= near:
        return 0, width, 0, height

    def extent(p: float) -> tuple[float, float]:
        hi = (p + r) / (z - r) if p + r >= 0 else (p + r) / (z + r)
        lo = (p - r) / (z - r) if p - r <= 0 else (p - r) / (z + r)
        return lo, hi

    (xl, xh), (yl, yh) = extent(x), extent(y)
    u0 = int(np.floor(K[0, 0] * xl + K[0, 2])) - 1
    u1 = int(np.ceil(K[0, 0] * xh + K[0, 2])) + 1
    v0 = int(np.floor(K[1, 1] * yl + K[1, 2])) - 1
    v1 = int(np.ceil(K[1, 1] * yh + K[1, 2])) + 1
    u0, u1, v0, v1 = max(u0, 0), min(u1, width), max(v0, 0), min(v1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


def pixel_rays(
    K: np.ndarray, T_cam_world: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre [3] (float64) and per-pixel world ray directions [3, H, W] float32.

    Pixel (u, v) is sampled at its centre (u + 0.5, v + 0.5); directions have camera z = 1.
    """
    R_wc = T_cam_world[:3, :3].T
    centre = -R_wc @ T_cam_world[:3, 3]
    u = ((np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]).astype(np.float32)
    v = ((np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]).astype(np.float32)
    r = [[float(x) for x in row] for row in R_wc]
    dirs = np.empty((3, height, width), np.float32)
    for k in range(3):
        dirs[k] = r[k][0] * u[None, :] + r[k][1] * v[:, None] + r[k][2]
    return centre, dirs


def cast_image(
    prims: list[Primitive],
    time: float,
    K: np.ndarray,
    T_cam_world: np.ndarray,
    centre: np.ndarray,
    dirs: np.ndarray,
    near: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] float32 (inf where empty) and primitive index [H, W] int32 (-1) for a view.

    dirs: [3, H, W] from pixel_rays. Each primitive is only tested against the rays in its
    conservative screen rectangle.
    """
    height, width = dirs.shape[1:]
    depth = np.full((height, width), np.inf, np.float32)
    index = np.full((height, width), -1, np.int32)
    for i, prim in enumerate(prims):
        A, c = prim.pose(time)
        box = (
            (0, width, 0, height)
            if prim.inside
            else _screen_box(A, c, prim.shape, K, T_cam_world, width, height, near)
        )
        if box is None:
            continue
        u0, u1, v0, v1 = box
        o, d = _local(A, c, centre, dirs[:, v0:v1, u0:u1])
        t = intersect(prim.shape, prim.inside, o, d, near)
        dview, iview = depth[v0:v1, u0:u1], index[v0:v1, u0:u1]
        closer = t < dview
        dview[closer] = t[closer]
        iview[closer] = i
    return depth, index


@dataclass
class Surface:
    normal: tuple[np.ndarray, ...]  # 3 arrays [M]: unit world normal, facing the ray
    uv: tuple[
        np.ndarray, np.ndarray
    ]  # 2 arrays [M]: surface coordinates in world units (rest shape)
    face: np.ndarray  # [M] int8 face id (boxes: 2 * axis + (side > 0); ellipsoids: 0)


def local_points(
    prim: Primitive, time: float, origin: np.ndarray, d: tuple[np.ndarray, ...], t: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Local (material) coordinates of the hits at parameter t [M] along world rays d (3 x [M])."""
    A, c = prim.pose(time)
    o, dl = _local(A, c, origin, d)
    return tuple(float(o[k]) + t * dl[k] for k in range(3))


def surface(
    prim: Primitive, time: float, origin: np.ndarray, d: tuple[np.ndarray, ...], t: np.ndarray
) -> Surface:
    """Hit geometry on ``prim`` for world rays d (3 arrays [M]) that hit it at parameter t [M]."""
    px, py, pz = p = local_points(prim, time, origin, d, t)
    s = [float(v) for v in prim.rest_scale]
    if prim.shape == ELLIPSOID:
        n_local = p
        radius = sum(s) / 3
        r = np.sqrt(px * px + py * py + pz * pz)
        uv = (
            np.arctan2(px, pz) * radius,
            np.arcsin(np.clip(py / np.maximum(r, 1e-9), -1, 1)) * radius,
        )
        face = np.zeros(len(t), np.int8)
    else:
        ax, ay, az = np.abs(px), np.abs(py), np.abs(pz)
        axis = np.where((ax >= ay) & (ax >= az), 0, np.where(ay >= az, 1, 2))
        coord = np.where(axis == 0, px, np.where(axis == 1, py, pz))
        side = coord > 0
        face = (2 * axis + side).astype(np.int8)
        sign = np.where(side, 1.0, -1.0).astype(t.dtype)
        zero = np.zeros_like(t)
        n_local = tuple(np.where(axis == k, sign, zero) for k in range(3))
        # surface coordinates: the two other local axes, in world units of the rest shape
        u = np.where(axis == 0, py * s[1], np.where(axis == 1, pz * s[2], px * s[0]))
        v = np.where(axis == 0, pz * s[2], np.where(axis == 1, px * s[0], py * s[1]))
        uv = (u + 7.0 * face, v + 7.0 * face)
    M = np.linalg.inv(prim.pose(time)[0])  # world normal = A^-T n_local
    m = [[float(x) for x in row] for row in M]
    n = [m[0][k] * n_local[0] + m[1][k] * n_local[1] + m[2][k] * n_local[2] for k in range(3)]
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    flip = np.where(n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0, -1.0, 1.0).astype(
        t.dtype
    ) / np.maximum(norm, 1e-9)
    return Surface(tuple(nk * flip for nk in n), uv, face)
