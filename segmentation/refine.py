"""Point-query refinement of coarse dynamic masks (the paper's Algorithm 1).

Algorithm 1 (β = 0.3, γ = 5): P ← the dynamic pixels of the coarse mask C. While P is not empty,
sample a pixel p of P uniformly (seeded) and query the segmenter with p, giving a segment S. If
|S| ≥ γ and |S ∩ C| / |S| ≥ β the segment is kept and its pixels are removed from P; otherwise
only p is removed. The refined mask is the union of the kept segments and C.

Segmenters implement :class:`PromptSegmenter` (``set_image(image)``, ``query_point(xy) -> mask``).
Two backends ship:

- :class:`RegionSegmenter` (default, needs no downloaded weights): superpixels of the image merged
  bottom-up by colour, semantic-feature and edge similarity, computed once per image; a query
  returns the merged region under the point.
- :class:`Sam2Segmenter`: SAM2's image predictor, used when the ``sam2`` package is installed and
  a checkpoint is configured.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import cv2
import numpy as np


@runtime_checkable
class PromptSegmenter(Protocol):
    """An image segmenter prompted with one point.

    ``set_image(image [H, W, 3] uint8)`` prepares an image (expensive, once per image);
    ``query_point((x, y))`` returns the segment [H, W] bool under the continuous pixel position
    (x, y) (the centre of pixel (u, v) is (u + 0.5, v + 0.5)).

    A segmenter whose answer is the same for every pixel of the returned segment (a partition of
    the image) may set ``partition = True``: Algorithm 1 then drops a rejected segment's pixels
    from P at once, which gives the same result as querying each of them.
    """

    def set_image(self, image: np.ndarray) -> None: ...

    def query_point(self, xy: tuple[float, float]) -> np.ndarray: ...


@dataclass
class RefineConfig:
    enabled: bool = True  # False = the ablation without refinement (final = coarse)
    beta: float = 0.3  # minimum share of a segment inside the coarse mask
    gamma: int = 5  # minimum segment size in pixels
    seed: int = 0
    max_queries: int | None = None  # cap on segmenter queries per image (None = until P is empty)
    backend: Literal["regions", "sam2"] = "regions"
    # RegionSegmenter
    superpixel_px: int = 8  # mean superpixel side in pixels
    compactness: float = 12.0  # SLIC compactness (higher = more regular superpixels)
    # stop merging regions when their distance exceeds this (chosen on synthetic validation clips)
    merge_threshold: float = 2.0
    colour_scale: float = 12.0  # Lab distance that counts as 1
    semantic_weight: float = 1.0  # weight of (1 - cosine similarity) of semantic features
    edge_weight: float = (
        1.0  # weight of the mean Lab gradient along the shared boundary / colour_scale
    )
    max_region_share: float = 0.25  # regions never grow beyond this share of the image
    # Sam2Segmenter
    sam2_checkpoint: str | None = None
    sam2_config: str | None = None  # model config name, e.g. "configs/sam2.1/sam2.1_hiera_t.yaml"


def refine_mask(
    coarse: np.ndarray,  # [H, W] bool
    segmenter: PromptSegmenter,
    *,
    beta: float = 0.3,
    gamma: int = 5,
    seed: int | np.random.Generator = 0,
    max_queries: int | None = None,
) -> np.ndarray:
    """Algorithm 1 on one image; ``segmenter.set_image`` must have been called. Returns [H, W]
    bool."""
    coarse = np.asarray(coarse)
    if coarse.ndim != 2:
        raise ValueError(f"refine_mask: coarse mask must be [H, W], got {coarse.shape}")
    coarse = coarse.astype(bool)
    h, w = coarse.shape
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    partition = bool(getattr(segmenter, "partition", False))
    remaining = coarse.ravel().copy()  # P
    final = coarse.ravel().copy()
    n_left = int(remaining.sum())
    queries = 0
    while n_left > 0 and (max_queries is None or queries < max_queries):
        # uniform sample among the remaining pixels without listing them every time
        k = int(rng.integers(n_left))
        p = int(np.flatnonzero(remaining)[k])
        y, x = divmod(p, w)
        seg = np.asarray(segmenter.query_point((x + 0.5, y + 0.5)))
        queries += 1
        if seg.shape != (h, w):
            raise ValueError(f"segmenter returned a mask of shape {seg.shape}, expected {(h, w)}")
        seg = seg.astype(bool).ravel()
        size = int(seg.sum())
        inside = int(np.count_nonzero(seg & coarse.ravel()))
        if size >= gamma and inside >= beta * size:
            final |= seg
            remaining &= ~seg
        elif partition and seg[p]:
            remaining &= ~seg
        remaining[p] = False
        n_left = int(remaining.sum())
    return final.reshape(h, w)


def refine_masks(
    frames: np.ndarray,  # [N, H, W, 3] uint8
    coarse: np.ndarray,  # [N, H, W] bool
    segmenter: PromptSegmenter,
    cfg: RefineConfig | None = None,
    *,
    features: np.ndarray | None = None,  # [N, C, h, w] semantic maps for segmenters that use them
    progress: bool = False,
) -> np.ndarray:
    """Algorithm 1 on every frame (seeded per frame from ``cfg.seed``). Returns [N, H, W] bool."""
    return refine_mask_sets(frames, [coarse], segmenter, cfg, features=features, progress=progress)[
        0
    ]


def refine_mask_sets(
    frames: np.ndarray,  # [N, H, W, 3] uint8
    seed_sets: list[np.ndarray],  # each [N, H, W] bool
    segmenter: PromptSegmenter,
    cfg: RefineConfig | None = None,
    *,
    features: np.ndarray | None = None,
    progress: bool = False,
) -> list[np.ndarray]:
    """:func:`refine_masks` of several seed masks of the same frames, each frame's image set once
    for all of them: the same results as one call per set."""
    from tqdm import tqdm

    cfg = cfg or RefineConfig()
    for coarse in seed_sets:
        if frames.shape[:3] != coarse.shape:
            raise ValueError(
                f"refine_masks: frames {frames.shape} and coarse masks {coarse.shape} disagree"
            )
    if not cfg.enabled:
        return [coarse.astype(bool).copy() for coarse in seed_sets]
    outs = [np.zeros(coarse.shape, bool) for coarse in seed_sets]
    for i in tqdm(range(len(frames)), desc="refine", disable=not progress, leave=False):
        todo = [k for k, coarse in enumerate(seed_sets) if coarse[i].any()]
        if not todo:
            continue
        if features is not None and isinstance(segmenter, RegionSegmenter):
            segmenter.set_image(frames[i], features=features[i])
        else:
            segmenter.set_image(frames[i])
        for k in todo:
            outs[k][i] = refine_mask(
                seed_sets[k][i],
                segmenter,
                beta=cfg.beta,
                gamma=cfg.gamma,
                seed=np.random.default_rng([cfg.seed, i]),
                max_queries=cfg.max_queries,
            )
    return outs


# ----------------------------------------------------------------------------- default backend


def lab_image(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> CIE Lab float32 (L in 0..100, a and b centred on 0)."""
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float32)
    lab[..., 0] *= 100.0 / 255.0
    lab[..., 1:] -= 128.0
    return lab


def _region_means(labels: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """labels [H, W] int in [0, n), values [H, W, C] -> per-label means [n, C]."""
    flat = labels.ravel()
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    out = np.stack(
        [np.bincount(flat, values[..., c].ravel(), minlength=n) for c in range(values.shape[-1])],
        -1,
    )
    return out / np.maximum(counts, 1)[:, None]


def _region_semantics(sp: np.ndarray, features: np.ndarray, n: int) -> np.ndarray:
    """[n, C] mean semantic feature of each of the n superpixels ``sp`` [H, W]: the nearest
    feature cell of every other pixel, averaged per superpixel (``features`` [C, h, w] covers the
    image at any resolution)."""
    if features.ndim != 3:
        raise ValueError(f"RegionSegmenter: features must be [C, h, w], got {features.shape}")
    h, w = sp.shape
    c, fh, fw = features.shape
    ys = np.arange(0, h, 2)
    xs = np.arange(0, w, 2)
    iy = np.minimum(((ys + 0.5) * fh / h).astype(int), fh - 1)
    ix = np.minimum(((xs + 0.5) * fw / w).astype(int), fw - 1)
    cell = (iy[:, None] * fw + ix[None, :]).ravel()
    lab_sub = sp[ys][:, xs].ravel()
    flat = np.asarray(features, np.float32).reshape(c, -1)[:, cell]  # [C, P]
    cnt = np.bincount(lab_sub, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(lab_sub, flat[i], minlength=n) for i in range(c)], -1)
    sem = sums / np.maximum(cnt, 1)[:, None]
    # superpixels missed by the subsampling take their centre pixel's cell
    missing = np.flatnonzero(cnt == 0)
    if len(missing):
        yy, xx = np.nonzero(np.isin(sp, missing))
        first = {}
        for y_, x_ in zip(yy, xx):
            first.setdefault(int(sp[y_, x_]), (y_, x_))
        for lbl, (y_, x_) in first.items():
            fy = min(int((y_ + 0.5) * fh / h), fh - 1)
            fx = min(int((x_ + 0.5) * fw / w), fw - 1)
            sem[lbl] = features[:, fy, fx]
    return sem


def _adjacency(
    sp: np.ndarray, lab: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The adjacent superpixel pairs (keys lo * n + hi, sorted), their boundary lengths and the
    Lab gradient summed along each boundary."""
    gx = np.abs(np.diff(lab, axis=1)).sum(-1)  # [H, W-1]
    gy = np.abs(np.diff(lab, axis=0)).sum(-1)  # [H-1, W]
    a = np.concatenate([sp[:, :-1].ravel(), sp[:-1, :].ravel()])
    b = np.concatenate([sp[:, 1:].ravel(), sp[1:, :].ravel()])
    g = np.concatenate([gx.ravel(), gy.ravel()])
    keep = a != b
    a, b, g = a[keep], b[keep], g[keep]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo.astype(np.int64) * n + hi
    uniq, inv = np.unique(key, return_inverse=True)
    blen = np.bincount(inv).astype(np.float64)
    bsum = np.bincount(inv, g).astype(np.float64)
    return uniq, blen, bsum


def _greedy_merge(
    colour: np.ndarray,  # [n, 3] mean Lab per region (updated in place)
    sem: np.ndarray | None,  # [n, C] mean semantic features per region (updated in place)
    count: np.ndarray,  # [n] pixels per region (updated in place)
    pairs: np.ndarray,  # [E] adjacent pairs as lo * n + hi
    blen: np.ndarray,  # [E] boundary lengths
    bsum: np.ndarray,  # [E] summed boundary gradients
    cfg: RefineConfig,
    max_size: float,
) -> np.ndarray:
    """Merge the closest adjacent pair of regions while one is closer than
    ``cfg.merge_threshold`` and the merged region stays within ``max_size`` pixels; returns the
    parent of each region [n] (a region merged into another points at it)."""
    n = len(colour)
    edges: dict[int, dict[int, list[float]]] = {i: {} for i in range(n)}
    for k, length, gsum in zip(pairs.tolist(), blen.tolist(), bsum.tolist()):
        i, j = divmod(k, n)
        edges[i][j] = [length, gsum]
        edges[j][i] = edges[i][j]
    semn = None
    if sem is not None:
        semn = sem / (np.linalg.norm(sem, axis=1, keepdims=True) + 1e-8)

    def dists(i: int, ks: np.ndarray, length: np.ndarray, gsum: np.ndarray) -> np.ndarray:
        """Distances between region i and its neighbours ks (vectorised)."""
        d = np.linalg.norm(colour[ks] - colour[i], axis=1) / cfg.colour_scale
        if semn is not None:
            d += cfg.semantic_weight * (1.0 - semn[ks] @ semn[i])
        return d + cfg.edge_weight * gsum / np.maximum(length, 1.0) / cfg.colour_scale

    # lazy heap of (distance, i, j, version of i, version of j); stale entries are skipped
    ei, ej = divmod(pairs, n)
    d0 = np.linalg.norm(colour[ei] - colour[ej], axis=1) / cfg.colour_scale
    if semn is not None:
        d0 += cfg.semantic_weight * (1.0 - np.einsum("kc,kc->k", semn[ei], semn[ej]))
    d0 += cfg.edge_weight * bsum / np.maximum(blen, 1.0) / cfg.colour_scale
    heap = [
        (float(d), int(a), int(b), 0, 0) for d, a, b in zip(d0, ei, ej) if d <= cfg.merge_threshold
    ]
    heapq.heapify(heap)
    parent = np.arange(n)
    alive = np.ones(n, bool)
    version = [0] * n
    while heap:
        d, i, j, vi, vj = heapq.heappop(heap)
        if not (alive[i] and alive[j]) or version[i] != vi or version[j] != vj:
            continue
        if count[i] + count[j] > max_size:
            continue
        # merge j into i
        tot = count[i] + count[j]
        colour[i] = (colour[i] * count[i] + colour[j] * count[j]) / tot
        if sem is not None:
            sem[i] = (sem[i] * count[i] + sem[j] * count[j]) / tot
            semn[i] = sem[i] / (np.linalg.norm(sem[i]) + 1e-8)
        count[i] = tot
        alive[j] = False
        parent[j] = i
        for k, (length, gsum) in edges.pop(j).items():
            del edges[k][j]
            if k == i:
                continue
            if k in edges[i]:
                edges[i][k][0] += length
                edges[i][k][1] += gsum
            else:
                edges[i][k] = [length, gsum]
                edges[k][i] = edges[i][k]
        version[i] += 1
        if not edges[i]:
            continue
        ks = np.fromiter(edges[i].keys(), np.int64, len(edges[i]))
        lg = np.array(list(edges[i].values()))
        for k, dk in zip(ks.tolist(), dists(i, ks, lg[:, 0], lg[:, 1]).tolist()):
            if dk <= cfg.merge_threshold:
                a_, b_ = (i, k) if i < k else (k, i)
                heapq.heappush(heap, (dk, a_, b_, version[a_], version[b_]))
    return parent


def _roots(parent: np.ndarray) -> np.ndarray:
    """The root of every node of a forest given by ``parent`` [n]."""
    root = parent.copy()
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            return root
        root = nxt


class RegionSegmenter:
    """Superpixels merged bottom-up by colour, semantic features and boundary edges.

    ``set_image(image, features=None)``: SLIC superpixels in Lab, then greedy merging of the most
    similar adjacent pair (distance = mean-Lab difference / colour_scale + semantic_weight ·
    (1 - cosine of mean semantic features) + edge_weight · mean Lab gradient on the shared
    boundary / colour_scale), until no pair is closer than ``merge_threshold``. ``features`` is an
    optional [C, h, w] semantic map covering the image (any resolution).
    """

    partition = True

    def __init__(self, cfg: RefineConfig | None = None):
        self.cfg = cfg or RefineConfig()
        self.labels: np.ndarray | None = None  # [H, W] int region per pixel

    def set_image(self, image: np.ndarray, features: np.ndarray | None = None) -> None:
        from skimage.segmentation import slic

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(
                "RegionSegmenter.set_image: expected [H, W, 3] uint8, "
                f"got {image.shape} {image.dtype}"
            )
        cfg = self.cfg
        h, w = image.shape[:2]
        lab = lab_image(image)
        n_seg = max(2, (h * w) // max(1, cfg.superpixel_px**2))
        sp = slic(
            image,
            n_segments=n_seg,
            compactness=cfg.compactness,
            start_label=0,
            enforce_connectivity=True,
        )
        sp = np.unique(sp, return_inverse=True)[1].reshape(h, w)
        self.labels = self._merge(sp, lab, features)

    def _merge(self, sp: np.ndarray, lab: np.ndarray, features: np.ndarray | None) -> np.ndarray:
        """[H, W] region labels: the superpixels ``sp`` merged greedily, closest pair first."""
        cfg = self.cfg
        h, w = sp.shape
        n = int(sp.max()) + 1
        count = np.bincount(sp.ravel(), minlength=n).astype(np.float64)
        colour = _region_means(sp, lab, n)  # [n, 3]
        sem = None
        if features is not None and cfg.semantic_weight > 0:
            sem = _region_semantics(sp, features, n)
        pairs, blen, bsum = _adjacency(sp, lab, n)
        max_size = cfg.max_region_share * h * w
        parent = _greedy_merge(colour, sem, count, pairs, blen, bsum, cfg, max_size)
        return _roots(parent)[sp]

    def query_point(self, xy: tuple[float, float]) -> np.ndarray:
        if self.labels is None:
            raise RuntimeError("RegionSegmenter.query_point called before set_image")
        h, w = self.labels.shape
        u = min(max(int(np.floor(xy[0])), 0), w - 1)
        v = min(max(int(np.floor(xy[1])), 0), h - 1)
        return self.labels == self.labels[v, u]


# ----------------------------------------------------------------------------- SAM2 backend


def sam2_available(cfg: RefineConfig) -> bool:
    """True when the ``sam2`` package imports and a checkpoint and model config are configured."""
    if not cfg.sam2_checkpoint or not cfg.sam2_config:
        return False
    try:
        import sam2  # noqa: F401
    except ImportError:
        return False
    from pathlib import Path

    return Path(cfg.sam2_checkpoint).is_file()


class Sam2Segmenter:
    """SAM2's image predictor; a query returns the highest-scoring of its three candidate masks."""

    partition = False

    def __init__(self, checkpoint: str, config: str, device: str | None = None):
        import torch

        try:
            from sam2.build_sam import build_sam2
            from sam2.sam2_image_predictor import SAM2ImagePredictor
        except ImportError as e:
            raise ImportError(
                "the sam2 refinement backend needs the sam2 package (pip install sam2)"
            ) from e
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.predictor = SAM2ImagePredictor(build_sam2(config, checkpoint, device=device))

    def set_image(self, image: np.ndarray) -> None:
        self.predictor.set_image(image)

    def query_point(self, xy: tuple[float, float]) -> np.ndarray:
        # SAM2 takes point coordinates in pixels with the same continuous convention
        masks, scores, _ = self.predictor.predict(
            point_coords=np.array([[xy[0], xy[1]]], np.float32),
            point_labels=np.array([1], np.int32),
            multimask_output=True,
        )
        return np.asarray(masks[int(np.argmax(scores))]) > 0.5


def build_segmenter(cfg: RefineConfig | None = None) -> PromptSegmenter:
    """The configured backend: SAM2 when asked for and available, else the region segmenter."""
    cfg = cfg or RefineConfig()
    if cfg.backend == "sam2":
        if not sam2_available(cfg):
            raise ValueError(
                "refine.backend=sam2 needs the sam2 package and refine.sam2_checkpoint (an "
                "existing file) and refine.sam2_config; install sam2 or set refine.backend=regions"
            )
        return Sam2Segmenter(cfg.sam2_checkpoint, cfg.sam2_config)
    return RegionSegmenter(cfg)
