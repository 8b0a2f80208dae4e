"""Differentiable, staticness-aware Gaussian rasterizer in pure PyTorch (CPU and CUDA).

    out = rasterize(means, quats, scales, opacities, colors, staticness, T_cam_world, K, W, H)

Conventions: OpenCV camera axes (x right, y down, z forward); ``T_cam_world`` maps world points into
the camera; the centre of pixel (u, v) lies at continuous image coordinates (u + 0.5, v + 0.5)
(COLMAP's convention), so a point projecting to (x, y) = K @ p / z falls in pixel
(floor(x), floor(y)).

Image formation (per pixel, Gaussians in increasing view depth):

    alpha'_i = min(0.99, o_i * exp(-1/2 d^T Sigma'^-1 d)), skipped when alpha'_i < 1/255
    c = sum_i c_i s_i alpha'_i prod_{j<i} (1 - s_j alpha'_j) + T_final * background

stopping before the Gaussian that would bring the transmittance below 1e-4. Sigma' is the EWA
projection J W Sigma W^T J^T of the 3D covariance plus a 0.3 px^2 low-pass. A Gaussian with
staticness s = 0 neither shows nor occludes; s = 1 everywhere is standard 3D Gaussian Splatting.

How it is fast without custom kernels:
1. Projection (per Gaussian, plain autograd ops) gives 2D means, conics and depths; the camera pose
   is an ordinary differentiable input.
2. Binning (no autograd): every Gaussian is listed in the screen tiles its opacity-aware ellipse
   (alpha' >= 1/255) touches (exact ellipse/rectangle test); entries are sorted by (tile, depth).
3. Tiles are processed in chunks of tiles with similar entry counts, padded to a dense
   [tiles, entries, pixels] block. The exponent of alpha' is a quadratic polynomial in the pixel's
   offset inside the tile, so one small matrix product evaluates it for every cell of a block;
   transmittance is a cumulative product along the entry axis and the colour sum a batched matrix
   product. No per-(pixel, Gaussian) index lists are ever built.
4. A hand-written backward (``torch.autograd.Function``) recomputes each block instead of storing
   it, so memory stays at the per-entry level; per-entry gradients are reduced onto Gaussians.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
from torch import Tensor

from splatting.gaussians import quat_to_rotmat

__all__ = ["RasterSettings", "RenderOutput", "count_pairs", "project_gaussians", "rasterize"]


@dataclass(frozen=True)
class RasterSettings:
    """Rarely changed rasterizer options."""

    tile_width: int = 8
    tile_height: int = 8
    near: float = 0.01  # Gaussians with view depth z <= near are culled
    eps2d: float = 0.3  # isotropic low-pass added to the 2D covariance, px^2
    alpha_min: float = 1.0 / 255.0  # contributions below are skipped
    alpha_max: float = 0.99
    transmittance_min: float = 1e-4  # compositing stops before T would fall below this
    chunk_cells: int = 1 << 18  # cells (entries x pixels) per dense block
    exact_tile_test: bool = True  # drop tiles that the ellipse's bounding box touches but it misses
    parallel_blocks: bool = True  # CPU: spread blocks over torch.get_num_threads() worker threads


@dataclass
class RenderOutput:
    color: Tensor  # [H, W, C] composited colour including the background
    alpha: Tensor  # [H, W] accumulated s * alpha'
    depth: Tensor  # [H, W] expected view depth (sum w z / sum w; 0 where nothing is drawn)
    depth_accum: Tensor  # [H, W] sum w z (no normalisation)
    means2d: Tensor  # [N, 2] projected centres in pixels; call .retain_grad() for densification
    radii: Tensor  # [N] screen-space extent in pixels (0 = culled / not drawn)
    num_entries: int  # (tile, Gaussian) entries after binning
    num_cells: int  # evaluated (pixel, Gaussian) cells, padding included


# ---------------------------------------------------------------------------------------------
# projection


def project_gaussians(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3]
    T_cam_world: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    eps2d: float = 0.3,
    near: float = 0.01,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EWA projection. Returns means2d [N, 2], conics [N, 3] (a, b, c of the inverse 2D
    covariance [[a, b], [b, c]]), view depths z [N] and a validity mask [N] (z > near, finite)."""
    R = T_cam_world[:3, :3]
    t = T_cam_world[:3, 3]
    p = means @ R.T + t  # [N, 3]
    z = p[:, 2]
    valid = z > near
    zs = torch.where(valid, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xz = p[:, 0] / zs
    yz = p[:, 1] / zs
    means2d = torch.stack([fx * xz + cx, fy * yz + cy], dim=-1)
    # Jacobian evaluated at a position clamped to a margin around the view frustum (as 3DGS does),
    # which keeps far off-screen Gaussians from exploding.
    lim_x_pos = (width - cx) / fx + 0.3 * width / fx
    lim_x_neg = cx / fx + 0.3 * width / fx
    lim_y_pos = (height - cy) / fy + 0.3 * height / fy
    lim_y_neg = cy / fy + 0.3 * height / fy
    tx = torch.maximum(torch.minimum(xz, lim_x_pos), -lim_x_neg)
    ty = torch.maximum(torch.minimum(yz, lim_y_pos), -lim_y_neg)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs, zero, fy / zs, -fy * ty / zs], dim=-1).reshape(
        -1, 2, 3
    )
    M = quat_to_rotmat(quats) * scales[:, None, :]  # R_g diag(s)
    JW = J @ R  # [N, 2, 3]
    JWM = JW @ M
    cov = JWM @ JWM.transpose(1, 2)  # [N, 2, 2]
    sa = cov[:, 0, 0] + eps2d
    sb = cov[:, 0, 1]
    sc = cov[:, 1, 1] + eps2d
    det = sa * sc - sb * sb
    valid = valid & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([sc / det, -sb / det, sa / det], dim=-1)
    return means2d, conics, z, valid


# ---------------------------------------------------------------------------------------------
# binning (no autograd)


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """x[idx] for a 1-D index along the first axis (index_select: the same values, and on the CPU
    several times faster than advanced indexing)."""
    return x.index_select(0, idx)


@dataclass
class _Plan:
    """Work layout: entries (tile, Gaussian) sorted by (tile, depth), regrouped into dense blocks.

    Block b holds tiles ``chunks[b][0]`` ([Tc]) with ``L`` entry slots each, stored as the
    contiguous slice ``[offset, offset + Tc * L)`` of the padded arrays; unused slots point to
    the dummy Gaussian index N."""

    pad_gauss: Tensor  # [E_pad] Gaussian index per slot (N = padding)
    pad_tile: Tensor  # [E_pad] tile index per slot
    chunks: list[tuple[Tensor, int, int]]  # (tile ids [Tc], offset, L)
    num_entries: int
    num_tiles_x: int
    num_tiles_y: int
    radii: Tensor  # [N]


def _min_q_outside(
    a: Tensor, b: Tensor, c: Tensor, X0: Tensor, X1: Tensor, Y0: Tensor, Y1: Tensor
) -> Tensor:
    """Minimum of q(X, Y) = a X^2 + 2 b XY + c Y^2 (positive definite) over the rectangle
    [X0, X1] x [Y0, Y1], elementwise, where the rectangle does not contain the origin.

    q falls along the segment from any point to the origin, and that segment leaves the rectangle
    through an edge facing the origin, so the minimum lies on one: X = X0 if X0 > 0, else X1
    (alike for Y). Where no vertical edge faces it, X1's value is still a value on the rectangle,
    so the minimum of the two stays exact."""

    def on_vertical(X: Tensor) -> Tensor:
        Y = torch.minimum(torch.maximum(-b * X / c, Y0), Y1)
        return a * X * X + 2 * b * X * Y + c * Y * Y

    def on_horizontal(Y: Tensor) -> Tensor:
        X = torch.minimum(torch.maximum(-b * Y / a, X0), X1)
        return a * X * X + 2 * b * X * Y + c * Y * Y

    return torch.minimum(
        on_vertical(torch.where(X0 > 0, X0, X1)), on_horizontal(torch.where(Y0 > 0, Y0, Y1))
    )


def _bin(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    z: Tensor,
    valid: Tensor,
    width: int,
    height: int,
    s: RasterSettings,
) -> _Plan:
    dev = means2d.device
    n = means2d.shape[0]
    tw, th = s.tile_width, s.tile_height
    ntx, nty = (width + tw - 1) // tw, (height + th - 1) // th
    mx, my = means2d[:, 0], means2d[:, 1]
    a, b, c = conics.unbind(-1)
    det = a * c - b * b
    # alpha' >= alpha_min  <=>  q <= tau = 2 ln(o / alpha_min); pad slightly so the exact test
    # in the blocks decides the borderline pixels.
    tau = 2.0 * torch.log((opacities / s.alpha_min).clamp_min(1e-30))
    tau_pad = tau * (1 + 1e-4) + 1e-4
    ok = valid & (tau > 0) & (det > 0) & torch.isfinite(mx) & torch.isfinite(my)
    det = torch.where(ok, det, torch.ones_like(det))
    tau_pad = torch.where(ok, tau_pad, torch.zeros_like(tau_pad))
    rx = torch.sqrt(tau_pad * c / det)  # half-widths of the ellipse's bounding box
    ry = torch.sqrt(tau_pad * a / det)
    # pixel columns u whose centre u + 0.5 lies within [mx - rx, mx + rx]
    u0 = torch.ceil(mx - rx - 0.5).clamp(0, width)
    u1 = torch.floor(mx + rx - 0.5).clamp(-1, width - 1)
    v0 = torch.ceil(my - ry - 0.5).clamp(0, height)
    v1 = torch.floor(my + ry - 0.5).clamp(-1, height - 1)
    ok = ok & (u1 >= u0) & (v1 >= v0)
    radii = torch.where(ok, torch.maximum(rx, ry), torch.zeros_like(rx))

    # Gaussians in increasing depth, so entries are generated depth-ordered per tile
    idx = torch.nonzero(ok).squeeze(1)
    idx = _take(idx, torch.argsort(_take(z, idx), stable=True))
    tx0 = torch.div(_take(u0, idx), tw, rounding_mode="floor").long()
    tx1 = torch.div(_take(u1, idx), tw, rounding_mode="floor").long()
    ty0 = torch.div(_take(v0, idx), th, rounding_mode="floor").long()
    ty1 = torch.div(_take(v1, idx), th, rounding_mode="floor").long()
    nx = tx1 - tx0 + 1
    counts = nx * (ty1 - ty0 + 1)
    total = int(counts.sum())
    rep = torch.repeat_interleave(torch.arange(len(idx), device=dev), counts, output_size=total)
    local = torch.arange(total, device=dev) - _take(torch.cumsum(counts, 0) - counts, rep)
    nx_e = _take(nx, rep)
    etx = _take(tx0, rep) + local % nx_e
    ety = _take(ty0, rep) + torch.div(local, nx_e, rounding_mode="floor")
    eg = _take(idx, rep)

    if s.exact_tile_test and total:
        # minimum of q over the rectangle spanned by the tile's pixel centres
        X0 = etx.to(mx.dtype) * tw + 0.5 - _take(mx, eg)
        Y0 = ety.to(mx.dtype) * th + 0.5 - _take(my, eg)
        X1 = X0 + (tw - 1)
        Y1 = Y0 + (th - 1)
        ea, eb, ec = _take(a, eg), _take(b, eg), _take(c, eg)
        inside = (X0 <= 0) & (X1 >= 0) & (Y0 <= 0) & (Y1 >= 0)
        qmin = _min_q_outside(ea, eb, ec, X0, X1, Y0, Y1)
        keep = torch.nonzero(inside | (qmin <= _take(tau_pad, eg))).squeeze(1)
        eg, etx, ety = _take(eg, keep), _take(etx, keep), _take(ety, keep)

    etile = (ety * ntx + etx).int()
    etile, perm = torch.sort(etile, stable=True)  # entries of a tile stay in depth order
    eg = _take(eg, perm)
    num_entries = eg.numel()

    # blocks: tiles sorted by entry count, grouped so that padding to the longest stays small
    tile_counts = torch.bincount(etile, minlength=ntx * nty)
    tile_start = torch.cumsum(tile_counts, 0) - tile_counts
    order = torch.argsort(tile_counts, descending=True)
    nz = int(torch.count_nonzero(tile_counts))  # tiles with entries: order[:nz]
    tiles_nz = order[:nz]
    counts_sorted = _take(tile_counts, tiles_nz).tolist()
    p = th * tw
    chunks = []
    slot_len = []  # per tile of order[:nz]: the slots it gets (its block's L)
    offset = 0
    i = 0
    while i < nz:
        L = counts_sorted[i]
        j = min(i + max(1, s.chunk_cells // (L * p)), nz)
        chunks.append((order[i:j], offset, L))
        slot_len += [L] * (j - i)
        offset += (j - i) * L
        i = j
    # slot r of a tile holds its r-th entry, or the dummy index num_entries past its count
    lens = torch.tensor(slot_len, dtype=torch.long, device=dev)
    rep = torch.repeat_interleave(torch.arange(nz, device=dev), lens, output_size=offset)
    r = torch.arange(offset, device=dev) - _take(torch.cumsum(lens, 0) - lens, rep)
    first = _take(_take(tile_start, tiles_nz), rep)
    slot = torch.where(
        r < _take(_take(tile_counts, tiles_nz), rep), first + r, torch.full_like(r, num_entries)
    )
    pad_gauss = _take(torch.cat([eg, torch.full((1,), n, dtype=eg.dtype, device=dev)]), slot)
    pad_tile = _take(torch.cat([etile, torch.zeros(1, dtype=etile.dtype, device=dev)]), slot)
    return _Plan(pad_gauss, pad_tile, chunks, num_entries, ntx, nty, radii)


# ---------------------------------------------------------------------------------------------
# compositing


def _lane_basis(s: RasterSettings, dtype: torch.dtype, device: torch.device) -> Tensor:
    """[P, 6] monomials (lx^2, lx ly, ly^2, lx, ly, 1) of each lane's offset from the tile
    centre."""
    lane = torch.arange(s.tile_width * s.tile_height, device=device)
    # offsets from the tile's centre (small numbers keep the expanded polynomial accurate)
    lx = (lane % s.tile_width).to(dtype) + 0.5 - 0.5 * s.tile_width
    ly = torch.div(lane, s.tile_width, rounding_mode="floor").to(dtype) + 0.5 - 0.5 * s.tile_height
    return torch.stack([lx * lx, lx * ly, ly * ly, lx, ly, torch.ones_like(lx)], dim=-1)


def _slot_inputs(
    plan: _Plan, means2d, conics, opacities, staticness, colors, depths, s: RasterSettings
):
    """Per-slot data of the padded layout.

    log alpha' of slot e at lane offset (lx, ly) = k_e . (lx^2, lx ly, ly^2, lx, ly, 1), where
    k_e holds the conic and the Gaussian's centre relative to the tile centre (mu).
    Returns k [E_pad, 6], mu [E_pad, 2], staticness [E_pad], features [E_pad, C + 2] = (colour,
    depth, 1) so that one matrix product gives colour, depth and alpha sums."""
    dt = means2d.dtype
    g = plan.pad_gauss
    pad = g == means2d.shape[0]
    gc = torch.where(pad, torch.zeros_like(g), g)
    ox = ((plan.pad_tile % plan.num_tiles_x).to(dt) + 0.5) * s.tile_width
    oy = (
        torch.div(plan.pad_tile, plan.num_tiles_x, rounding_mode="floor").to(dt) + 0.5
    ) * s.tile_height
    m = _take(means2d, gc)
    mux = m[:, 0] - ox
    muy = m[:, 1] - oy
    a, b, c = _take(conics, gc).unbind(-1)
    log_o = torch.log(_take(opacities, gc).clamp_min(1e-30))
    k0 = log_o - 0.5 * (a * mux * mux + 2 * b * mux * muy + c * muy * muy)
    k0 = torch.where(pad, torch.full_like(k0, -1e4), k0)
    k = torch.stack([-0.5 * a, -b, -0.5 * c, a * mux + b * muy, b * mux + c * muy, k0], dim=-1)
    keep = (~pad).to(dt)
    stat = _take(staticness, gc) * keep
    d = _take(depths, gc)[:, None]
    feat = torch.cat([_take(colors, gc), d, torch.ones_like(d)], dim=1) * keep[:, None]
    return k, mux, muy, stat, feat


def _below_to_zero(x: Tensor, bound: float) -> Tensor:
    """In place: x where x >= bound, else 0 (one fused pass, unlike masked_fill on a comparison)."""
    # threshold keeps x > t; the largest value below ``bound`` in x's dtype makes that x >= bound
    t = torch.nextafter(
        torch.tensor(bound, dtype=x.dtype), torch.tensor(-1.0, dtype=x.dtype)
    ).item()
    return torch.nn.functional.threshold_(x, t, 0.0)


def _block_alpha(k: Tensor, basis_t: Tensor, tiles: int, L: int, s: RasterSettings) -> Tensor:
    """Unclamped alpha' [Tc, L, P] of a block, 0 where below alpha_min."""
    log_alpha = torch.mm(k, basis_t).view(tiles, L, -1)
    # values far below the cut-off would underflow to denormals, which are very slow on CPUs
    log_alpha.clamp_(min=math.log(s.alpha_min) - 2.0)
    return _below_to_zero(log_alpha.exp_(), s.alpha_min)


def _block_transmittance(
    alpha_u: Tensor, stat: Tensor, s: RasterSettings
) -> tuple[Tensor, Tensor, Tensor]:
    """From unclamped alpha' [Tc, L, P] and staticness [Tc, L, 1]: (alpha', 1 - beta, T) with
    beta = s alpha' and T_i = prod_{j<=i} (1 - beta_j), set to 0 from the first Gaussian that
    would bring it below the minimum (so blending stops there)."""
    alpha = alpha_u.clamp(max=s.alpha_max)
    one_m = (alpha * stat).neg_().add_(1.0)
    t = _below_to_zero(torch.cumprod(one_m, dim=1), s.transmittance_min)
    return alpha, one_m, t


def _block_weights(t: Tensor, inv_one_m: Tensor) -> Tensor:
    """w_i = beta_i T_{i-1} = T_i (1 / (1 - beta_i) - 1): 0 wherever T_i is."""
    return (inv_one_m - 1.0).mul_(t)


_POOL: ThreadPoolExecutor | None = None


def _for_each_block(
    fn: Callable[[int], None], count: int, device: torch.device, s: RasterSettings
) -> None:
    """Run fn(0 .. count-1). On the CPU with several intra-op threads, blocks are handed out to
    that many worker threads, each running its ops single-threaded: blocks are independent, and
    unlike intra-op parallelism this never waits at a barrier for a descheduled thread, so it keeps
    its speed on a busy machine. Blocks are ordered largest first, which balances the load."""
    global _POOL
    threads = torch.get_num_threads()
    if not s.parallel_blocks or device.type != "cpu" or threads < 2 or count < 2:
        for i in range(count):
            fn(i)
        return
    if _POOL is None or _POOL._max_workers != threads:
        _POOL = ThreadPoolExecutor(threads, thread_name_prefix="splat-block")
    # This also makes the workers single-threaded: a thread takes its intra-op thread count from
    # the process-wide setting at its first parallel op, and the pool's threads start inside map
    # (setting it in a worker initializer instead makes the blocks 2-3x slower).
    torch.set_num_threads(1)
    try:
        list(_POOL.map(fn, range(count)))
    finally:
        torch.set_num_threads(threads)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, means2d, conics, opacities, staticness, colors, depths, plan, width, height, settings
    ):
        s: RasterSettings = settings
        dev, dt = means2d.device, means2d.dtype
        nf = colors.shape[1] + 2
        p = s.tile_width * s.tile_height
        basis_t = _lane_basis(s, dt, dev).T.contiguous()
        k, mux, muy, stat, feat = _slot_inputs(
            plan, means2d, conics, opacities, staticness, colors, depths, s
        )
        out = torch.zeros(plan.num_tiles_x * plan.num_tiles_y, nf, p, dtype=dt, device=dev)
        keep = any(ctx.needs_input_grad[:6])
        saved: list = [None] * len(plan.chunks)

        def block(i: int) -> None:
            tiles, off, L = plan.chunks[i]
            tc = tiles.numel()
            sl = slice(off, off + tc * L)
            alpha_u = _block_alpha(k[sl], basis_t, tc, L, s)
            alpha, one_m, t = _block_transmittance(alpha_u, stat[sl].view(tc, L, 1), s)
            inv_one_m = one_m.reciprocal_()
            w = _block_weights(t, inv_one_m)
            out.index_copy_(
                0, tiles, torch.bmm(feat[sl].view(tc, L, nf).transpose(1, 2), w)
            )  # [Tc, C + 2, P]
            if keep:
                # kept for the backward pass rather than recomputed there: four block-sized
                # tensors instead of two, and six fewer passes over the block
                saved[i] = (alpha, t, inv_one_m, w)

        _for_each_block(block, len(plan.chunks), dev, s)
        ctx.save_for_backward(opacities, conics)
        ctx.slots = (k, mux, muy, stat, feat)
        ctx.blocks = saved
        ctx.plan, ctx.settings, ctx.width, ctx.height, ctx.n = (
            plan,
            s,
            width,
            height,
            means2d.shape[0],
        )
        img = _tiles_to_image(out.transpose(1, 2), plan, s, width, height)  # [H, W, C + 2]
        return img[..., : nf - 2], img[..., nf - 1], img[..., nf - 2]

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_depth):
        opacities, conics = ctx.saved_tensors
        plan: _Plan = ctx.plan
        s: RasterSettings = ctx.settings
        k, mux, muy, stat, feat = ctx.slots
        dev, dt = k.device, k.dtype
        nf = feat.shape[1]
        p = s.tile_width * s.tile_height
        shape = (ctx.height, ctx.width)
        g_color = torch.zeros(*shape, nf - 2, dtype=dt, device=dev) if g_color is None else g_color
        g_alpha = torch.zeros(shape, dtype=dt, device=dev) if g_alpha is None else g_alpha
        g_depth = torch.zeros(shape, dtype=dt, device=dev) if g_depth is None else g_depth
        # upstream gradient per pixel in the order of the features (colour, depth, alpha)
        g_img = torch.cat([g_color, g_depth[..., None], g_alpha[..., None]], dim=-1)
        g_tiles = (
            _image_to_tiles(g_img.to(dt), plan, s, ctx.width, ctx.height)
            .transpose(1, 2)
            .contiguous()
        )
        basis_t = _lane_basis(s, dt, dev).T.contiguous()  # [6, P]
        # per-slot gradients: d k (6), d staticness (1), d features (C + 2), stored transposed
        grad = torch.empty(7 + nf, k.shape[0], dtype=dt, device=dev)

        def block(i: int) -> None:
            (tiles, off, L), (alpha, t, inv_one_m, w) = plan.chunks[i], ctx.blocks[i]
            tc = tiles.numel()
            sl = slice(off, off + tc * L)
            st = stat[sl].view(tc, L, 1)
            G = _take(g_tiles, tiles)  # [Tc, C + 2, P]
            # g_i = dL/dw_i per cell, u_i = w_i g_i, suffix_i = sum_{j>i} u_j;
            # dL/dbeta_i = T_{i-1} g_i - suffix_i / (1 - beta_i) = (T_i g_i - suffix_i) / (1 -
            # beta_i),
            # which is 0 past the termination point because T and suffix are.
            g = torch.bmm(feat[sl].view(tc, L, nf), G)  # [Tc, L, P]
            u = w * g
            suffix = torch.cumsum(u, dim=1).neg_().add_(u.sum(1, keepdim=True))
            dbeta = g.mul_(t).sub_(suffix).mul_(inv_one_m)
            grad[6, sl] = (dbeta * alpha).sum(2).view(-1)  # staticness: sum of alpha' dL/dbeta
            # d log alpha' = s alpha' dL/dbeta where alpha' is below the clamp (else 0); the
            # clamped alpha' is below alpha_max exactly where the unclamped one is
            alpha_free = torch.nn.functional.threshold(alpha.neg(), -s.alpha_max, 0.0).neg_()
            dlog = dbeta.mul_(alpha_free).mul_(st)
            grad[:6, sl] = (
                torch.bmm(basis_t.expand(tc, 6, p), dlog.transpose(1, 2))
                .transpose(0, 1)
                .reshape(6, -1)
            )
            grad[7:, sl] = torch.bmm(G, w.transpose(1, 2)).transpose(0, 1).reshape(nf, -1)

        _for_each_block(block, len(plan.chunks), dev, s)
        g_idx = plan.pad_gauss
        gc = torch.where(g_idx == ctx.n, torch.zeros_like(g_idx), g_idx)
        a, b, c = _take(conics, gc).unbind(-1)
        dk0, dk1, dk2, dk3, dk4, dk5 = grad[:6]
        # chain rule from the polynomial coefficients back to (mu, conic, opacity)
        per = torch.stack(
            [
                dk3 * a + dk4 * b - dk5 * (a * mux + b * muy),  # d mu_x
                dk3 * b + dk4 * c - dk5 * (b * mux + c * muy),  # d mu_y
                -0.5 * dk0 + dk3 * mux - 0.5 * dk5 * mux * mux,  # d a
                -dk1 + dk3 * muy + dk4 * mux - dk5 * mux * muy,  # d b
                -0.5 * dk2 + dk4 * muy - 0.5 * dk5 * muy * muy,  # d c
                dk5 / _take(opacities, gc).clamp_min(1e-30),  # d opacity
                grad[6],  # d staticness
                *grad[7 : 7 + nf - 1],  # d colour, d depth
            ],
            dim=1,
        )
        acc = torch.zeros(ctx.n + 1, per.shape[1], dtype=dt, device=dev).index_add_(0, g_idx, per)[
            : ctx.n
        ]
        return (
            acc[:, 0:2],
            acc[:, 2:5],
            acc[:, 5],
            acc[:, 6],
            acc[:, 7 : 7 + nf - 2],
            acc[:, 7 + nf - 2],
            None,
            None,
            None,
            None,
        )


def _tiles_to_image(t: Tensor, plan: _Plan, s: RasterSettings, width: int, height: int) -> Tensor:
    """[n_tiles, P, C] -> [H, W, C]."""
    C = t.shape[-1]
    img = t.view(plan.num_tiles_y, plan.num_tiles_x, s.tile_height, s.tile_width, C)
    img = img.permute(0, 2, 1, 3, 4).reshape(
        plan.num_tiles_y * s.tile_height, plan.num_tiles_x * s.tile_width, C
    )
    return img[:height, :width]


def _image_to_tiles(img: Tensor, plan: _Plan, s: RasterSettings, width: int, height: int) -> Tensor:
    """[H, W, C] -> [n_tiles, P, C] (zero padding outside the image)."""
    C = img.shape[-1]
    Hp, Wp = plan.num_tiles_y * s.tile_height, plan.num_tiles_x * s.tile_width
    if (Hp, Wp) != (height, width):
        img = torch.nn.functional.pad(img, (0, 0, 0, Wp - width, 0, Hp - height))
    t = img.reshape(plan.num_tiles_y, s.tile_height, plan.num_tiles_x, s.tile_width, C)
    return t.permute(0, 2, 1, 3, 4).reshape(-1, s.tile_height * s.tile_width, C)


# ---------------------------------------------------------------------------------------------
# entry point


def _check(name: str, t: Tensor, shape: tuple, ref: Tensor) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"rasterize: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(d is not None and t.shape[i] != d for i, d in enumerate(shape)):
        want = "[" + ", ".join("N" if d is None else str(d) for d in shape) + "]"
        raise ValueError(f"rasterize: {name} must have shape {want}, got {list(t.shape)}")
    if t.device != ref.device or t.dtype != ref.dtype:
        raise ValueError(
            f"rasterize: {name} is {t.dtype} on {t.device}, means is {ref.dtype} on {ref.device}"
        )
    if not torch.isfinite(t).all():
        raise ValueError(f"rasterize: {name} contains NaN or Inf")


def rasterize(
    means: Tensor,  # [N, 3] world positions
    quats: Tensor,  # [N, 4] wxyz rotations (normalised inside)
    scales: Tensor,  # [N, 3] positive standard deviations
    opacities: Tensor,  # [N] in [0, 1]
    colors: Tensor,  # [N, C] (usually C = 3; see splatting.gaussians.colors_from_sh)
    staticness: Tensor,  # [N] in [0, 1]
    T_cam_world: Tensor,  # [4, 4] world -> camera (OpenCV axes)
    K: Tensor,  # [3, 3] intrinsics in pixels
    width: int,
    height: int,
    *,
    background: Tensor | None = None,  # [C], black by default
    settings: RasterSettings = RasterSettings(),
) -> RenderOutput:
    """Render Gaussians into a ``height x width`` image; differentiable w.r.t. every tensor input.

    See the module docstring for the image-formation model and conventions.
    """
    if not isinstance(means, Tensor) or means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(
            f"rasterize: means must have shape [N, 3], got {getattr(means, 'shape', type(means))}"
        )
    if not means.dtype.is_floating_point:
        raise ValueError(f"rasterize: means must be floating point, got {means.dtype}")
    n = means.shape[0]
    if colors.dim() != 2 or colors.shape[0] != n:
        raise ValueError(f"rasterize: colors must have shape [N, C], got {list(colors.shape)}")
    ch = colors.shape[1]
    for name, t, shape in [
        ("means", means, (n, 3)),
        ("quats", quats, (n, 4)),
        ("scales", scales, (n, 3)),
        ("opacities", opacities, (n,)),
        ("colors", colors, (n, ch)),
        ("staticness", staticness, (n,)),
        ("T_cam_world", T_cam_world, (4, 4)),
        ("K", K, (3, 3)),
    ]:
        _check(name, t, shape, means)
    if not (isinstance(width, int) and isinstance(height, int)) or width <= 0 or height <= 0:
        raise ValueError(
            f"rasterize: width and height must be positive integers, got {width}x{height}"
        )
    if background is None:
        background = torch.zeros(ch, dtype=means.dtype, device=means.device)
    _check("background", background, (ch,), means)

    means2d, conics, z, valid = project_gaussians(
        means, quats, scales, T_cam_world, K, width, height, settings.eps2d, settings.near
    )
    with torch.no_grad():
        plan = _bin(means2d, conics, opacities, z, valid, width, height, settings)
    color_acc, alpha, depth_acc = _Composite.apply(
        means2d, conics, opacities, staticness, colors, z, plan, width, height, settings
    )
    color = color_acc + (1.0 - alpha)[..., None] * background
    drawn = alpha > 1e-6
    depth = torch.where(
        drawn,
        depth_acc / torch.where(drawn, alpha, torch.ones_like(alpha)),
        torch.zeros_like(alpha),
    )
    num_cells = plan.pad_gauss.numel() * settings.tile_width * settings.tile_height
    return RenderOutput(
        color=color,
        alpha=alpha,
        depth=depth,
        depth_accum=depth_acc,
        means2d=means2d,
        radii=plan.radii,
        num_entries=plan.num_entries,
        num_cells=int(num_cells),
    )


@torch.no_grad()
def count_pairs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    staticness: Tensor,
    T_cam_world: Tensor,
    K: Tensor,
    width: int,
    height: int,
    settings: RasterSettings = RasterSettings(),
) -> int:
    """Number of (pixel, Gaussian) pairs with alpha' >= alpha_min (work statistics only)."""
    means2d, conics, z, valid = project_gaussians(
        means, quats, scales, T_cam_world, K, width, height, settings.eps2d, settings.near
    )
    plan = _bin(means2d, conics, opacities, z, valid, width, height, settings)
    k, *_ = _slot_inputs(plan, means2d, conics, opacities, staticness, colors, z, settings)
    basis_t = _lane_basis(settings, means.dtype, means.device).T.contiguous()
    total = 0
    for tiles, off, L in plan.chunks:
        tc = tiles.numel()
        total += int((_block_alpha(k[off : off + tc * L], basis_t, tc, L, settings) > 0).sum())
    return total


def bench_scene(
    n: int, width: int = 427, height: int = 240, focal: float | None = None, seed: int = 0
):
    """The rasterizer benchmark's scene: n Gaussians spread through the view frustum at depths
    2-10, per-axis screen size 0.7-6 px log-uniform, random rotations, opacity U[0.3, 0.7],
    random RGB, staticness 1; an identity camera with the given focal (default 0.9 * width)."""
    focal = 384.0 * width / 427 if focal is None else focal
    g = torch.Generator().manual_seed(seed)
    z = 2 + 8 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    cx, cy = width / 2, height / 2
    means = torch.stack([(u - cx) / focal * z, (v - cy) / focal * z, z], dim=1)
    px = torch.exp(math.log(0.7) + torch.rand(n, 3, generator=g) * math.log(6 / 0.7))
    scales = px * z[:, None] / focal
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1)
    opacities = 0.3 + 0.4 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    staticness = torch.ones(n)
    K = torch.tensor([[focal, 0, cx], [0, focal, cy], [0, 0, 1.0]])
    return dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=colors,
        staticness=staticness,
        T_cam_world=torch.eye(4),
        K=K,
        width=width,
        height=height,
    )
