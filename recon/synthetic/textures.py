"""Textures for the synthetic world: real photographs from scikit-image and procedural patterns.

A texture is a float32 RGB image in [0, 1] with a mip pyramid. Surfaces look textures up by
continuous texel coordinates with mirrored repetition (no seams) and trilinear filtering: the mip
level comes from the pixel footprint, so distant or grazing surfaces do not alias (flow on
aliased texture behaves nothing like flow on real video).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

# Photographs that ship inside the scikit-image wheel (no download). Colour first, then grey.
COLOUR_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "immunohistochemistry",
    "stereo_motorcycle",
)
GREY_PHOTOS = ("brick", "grass", "gravel", "camera", "coins", "moon", "page", "text", "cell")
PROCEDURAL = ("noise", "checker", "stripes", "dots", "tiles", "cells", "plain")

MAX_SIDE = 256  # photos are downscaled to this size; procedural textures are generated at it


@dataclass
class Texture:
    """A texture and its mip pyramid, packed into one padded atlas for single-pass lookups."""

    atlas: np.ndarray  # [Ha, Wa, 3] float32 in [0, 1], every level with a 1-texel mirrored border
    offsets: np.ndarray  # [L, 2] float32 atlas position (x, y) of each level's first texel
    scales: np.ndarray  # [L, 2] float32 size of each level relative to level 0 (x, y)
    shape: tuple[int, int]  # (h, w) of level 0
    name: str

    @property
    def num_levels(self) -> int:
        return len(self.offsets)


def _make_texture(img: np.ndarray, name: str) -> Texture:
    levels = [img]
    while min(levels[-1].shape[:2]) >= 8:
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT))
    h0, w0 = img.shape[:2]
    right_w = max(lv.shape[1] for lv in levels[1:]) + 2 if len(levels) > 1 else 0
    right_h = sum(lv.shape[0] + 2 for lv in levels[1:])
    atlas = np.zeros((max(h0 + 2, right_h), w0 + 2 + right_w, 3), np.float32)
    offsets, scales = [], []
    x, y = w0 + 2, 0
    for i, lv in enumerate(levels):
        h, w = lv.shape[:2]
        ox, oy = (0, 0) if i == 0 else (x, y)
        atlas[oy : oy + h + 2, ox : ox + w + 2] = cv2.copyMakeBorder(
            lv, 1, 1, 1, 1, cv2.BORDER_REFLECT
        )
        offsets.append((ox + 1, oy + 1))
        scales.append((w / w0, h / h0))
        if i > 0:
            y += h + 2
    return Texture(
        atlas, np.array(offsets, np.float32), np.array(scales, np.float32), (h0, w0), name
    )


@functools.cache
def _photo(name: str) -> np.ndarray:
    """A scikit-image sample photo as float32 RGB, longest side MAX_SIDE (cached, read-only)."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):  # stereo_motorcycle returns (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3].astype(np.float32) / 255.0
    scale = MAX_SIDE / max(img.shape[:2])
    if scale < 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    img.setflags(write=False)
    return img


def _fractal(
    rng: np.random.Generator, size: int, octaves: int, base: int, persistence: float
) -> np.ndarray:
    """Value noise: a sum of upsampled random grids, normalised to [0, 1]. [size, size]"""
    out = np.zeros((size, size), np.float32)
    amp, cells = 1.0, base
    for _ in range(octaves):
        grid = rng.random((cells + 1, cells + 1), dtype=np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        amp *= persistence
        cells *= 2
        if cells > size:
            break
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def _palette(rng: np.random.Generator, t: np.ndarray, n: int | None = None) -> np.ndarray:
    """Map a scalar field in [0, 1] through a random colour ramp. [h, w] -> [h, w, 3]"""
    n = n or int(rng.integers(2, 5))
    stops = np.sort(rng.random(n)).astype(np.float32)
    stops[0], stops[-1] = 0.0, 1.0
    colours = rng.random((n, 3)).astype(np.float32)
    flat = t.reshape(-1)
    rgb = np.stack([np.interp(flat, stops, colours[:, c]) for c in range(3)], axis=1)
    return rgb.reshape(*t.shape, 3).astype(np.float32)


def procedural(rng: np.random.Generator, kind: str, size: int = MAX_SIDE) -> np.ndarray:
    """A random procedural texture of the given kind (one of PROCEDURAL). [size, size, 3] float32"""
    s = size
    if kind == "noise":
        t = _fractal(rng, s, 7, int(rng.integers(2, 9)), float(rng.uniform(0.5, 0.85)))
        return _palette(rng, t)
    detail = _fractal(rng, s, 6, 8, float(rng.uniform(0.5, 0.8)))
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    if kind == "checker":
        n = int(rng.integers(2, 12))
        warp = (detail - 0.5) * float(rng.uniform(0, 0.4)) * s / n
        t = ((np.floor((xx + warp) * n / s) + np.floor((yy - warp) * n / s)) % 2).astype(np.float32)
        return _palette(rng, 0.75 * t + 0.25 * detail)
    if kind == "stripes":
        freq = float(rng.uniform(2, 20)) * 2 * np.pi / s
        ang = float(rng.uniform(0, np.pi))
        phase = (np.cos(ang) * xx + np.sin(ang) * yy) * freq + detail * float(rng.uniform(0, 6))
        return _palette(rng, 0.5 + 0.5 * np.sin(phase))
    if kind == "dots":
        img = _palette(rng, detail * 0.3)
        for _ in range(int(rng.integers(20, 200))):
            c = tuple(float(v) for v in rng.random(3))
            centre = (int(rng.integers(0, s)), int(rng.integers(0, s)))
            cv2.circle(
                img, centre, int(rng.integers(2, max(3, s // 8))), c, -1, lineType=cv2.LINE_AA
            )
        return img
    if kind == "tiles":
        n = int(rng.integers(3, 10))
        bw = max(1, int(rng.integers(1, max(2, s // (4 * n)))))
        rows = np.floor(yy * n / s)
        off = (rows % 2) * 0.5 * s / n
        line = ((xx + off) % (s / n) < bw) | (yy % (s / n) < bw)
        base = _palette(rng, 0.6 + 0.4 * detail)
        mortar = rng.random(3).astype(np.float32)
        base[line] = mortar
        return base
    if kind == "cells":  # Voronoi cells with random shades
        seeds = np.full((s, s), 255, np.uint8)
        n = int(rng.integers(10, 80))
        seeds[rng.integers(0, s, n), rng.integers(0, s, n)] = 0
        dist, labels = cv2.distanceTransformWithLabels(
            seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_CCOMP
        )
        shade = rng.random(int(labels.max()) + 1).astype(np.float32)[labels]
        return _palette(rng, 0.7 * shade + 0.3 * dist / max(float(dist.max()), 1e-6))
    if kind == "plain":  # weak texture: real walls and sky are like this
        t = 0.5 + (detail - 0.5) * float(rng.uniform(0.05, 0.3))
        return _palette(rng, t, 2)
    raise ValueError(f"unknown procedural texture {kind!r}; choose from {PROCEDURAL}")


def random_texture(rng: np.random.Generator, photo_prob: float) -> Texture:
    """A photo (probability ``photo_prob``) or a procedural texture, randomly recoloured."""
    if rng.random() < photo_prob:
        names = COLOUR_PHOTOS + GREY_PHOTOS
        name = names[int(rng.integers(len(names)))]
        img = _photo(name)
        if name in GREY_PHOTOS:  # tint grey photos so they are not all grey
            img = img * (0.4 + 0.6 * rng.random(3).astype(np.float32))
        else:
            img = img * rng.uniform(0.8, 1.2, 3).astype(np.float32)
        # random crop + flip so the same photo does not always look the same
        h, w = img.shape[:2]
        ch, cw = int(h * rng.uniform(0.5, 1.0)), int(w * rng.uniform(0.5, 1.0))
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        img = img[y0 : y0 + ch, x0 : x0 + cw]
        if rng.random() < 0.5:
            img = img[:, ::-1]
    else:
        name = PROCEDURAL[int(rng.integers(len(PROCEDURAL)))]
        img = procedural(rng, name)
    return _make_texture(np.ascontiguousarray(np.clip(img, 0, 1), dtype=np.float32), name)


def _mirror(x: np.ndarray, period: float) -> np.ndarray:
    """Fold coordinates into [0, period] with mirrored repetition."""
    m = x - (2 * period) * np.floor(x * (0.5 / period))
    return period - np.abs(m - period)


def _remap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of img at continuous array coordinates (x, y) [M] -> [M, C]."""
    m = x.size
    cols = 1024
    rows = -(-m // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:m], my[:m] = x, y
    out = cv2.remap(
        img,
        mx.reshape(rows, cols),
        my.reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(rows * cols, -1)[:m]


def sample(tex: Texture, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear, mirror-repeated lookup at texel coordinates u, v [M] and mip level lod [M].

    Levels below 0 are clipped to 0. Returns [M, 3] float32.
    """
    h, w = tex.shape
    u = _mirror(u, float(w))
    v = _mirror(v, float(h))
    top = tex.num_levels - 1
    if top == 0:
        return _remap(tex.atlas, u + (tex.offsets[0, 0] - 0.5), v + (tex.offsets[0, 1] - 0.5))
    lod = np.clip(lod, 0, top - 1e-3)
    base = lod.astype(np.int32)
    frac = (lod - base).astype(np.float32)[:, None]
    params = np.concatenate([tex.scales, tex.offsets - 0.5], axis=1)  # [L, 4]
    lo, hi = params[base], params[base + 1]
    a = _remap(tex.atlas, u * lo[:, 0] + lo[:, 2], v * lo[:, 1] + lo[:, 3])
    b = _remap(tex.atlas, u * hi[:, 0] + hi[:, 2], v * hi[:, 1] + hi[:, 3])
    b -= a
    b *= frac
    b += a
    return b
