"""Gaussians as a plain dict of raw parameters; activations happen here and nowhere else.

Raw parameters (``Gaussians``, all tensors on one device and dtype):

    means       [N, 3]      world positions
    scales      [N, 3]      log of the per-axis standard deviations
    quats       [N, 4]      rotation, wxyz, any norm (normalised on use)
    opacities   [N]         logit of opacity
    sh0         [N, 1, 3]   DC spherical-harmonic coefficient per colour channel
    shN         [N, K-1, 3] higher SH bands, K = (degree + 1)^2 (K-1 may be 0)
    staticness  [N]         logit of staticness (1 = static scene, 0 = transient)

PLY files use the INRIA 3DGS layout (x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2
rot_0..3) plus a ``staticness`` property, all raw values (opacity and staticness are logits,
scales are logs), so a round trip is exact. ``f_rest`` is stored channel-major like INRIA:
f_rest_{c*(K-1)+k} is band k of channel c.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from common.atomic import atomic_path

Gaussians = dict[str, Tensor]

PARAM_NAMES = ("means", "scales", "quats", "opacities", "sh0", "shN", "staticness")

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def sh_degree_of(params: Gaussians) -> int:
    k = 1 + params["shN"].shape[1]
    degree = int(round(math.sqrt(k))) - 1
    if num_sh_bases(degree) != k:
        raise ValueError(f"shN has {k - 1} bands; expected (degree+1)^2 - 1")
    return degree


def rgb_to_sh0(rgb: Tensor) -> Tensor:
    """[..., 3] colour in [0, 1] -> DC coefficient [..., 3]."""
    return (rgb - 0.5) / SH_C0


def sh0_to_rgb(sh0: Tensor) -> Tensor:
    return sh0 * SH_C0 + 0.5


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """Real SH basis functions [N, (degree+1)^2] (INRIA convention and signs) of unit directions
    [N, 3], for degree <= 3."""
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree > 0:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            SH_C2[0] * xy,
            SH_C2[1] * yz,
            SH_C2[2] * (2.0 * zz - xx - yy),
            SH_C2[3] * xz,
            SH_C2[4] * (xx - yy),
        ]
        if degree > 2:
            out += [
                SH_C3[0] * y * (3 * xx - yy),
                SH_C3[1] * xy * z,
                SH_C3[2] * y * (4 * zz - xx - yy),
                SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                SH_C3[4] * x * (4 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy),
                SH_C3[6] * x * (xx - 3 * yy),
            ]
    return torch.stack(out, dim=-1)


def eval_sh(coeffs: Tensor, dirs: Tensor, degree: int) -> Tensor:
    """Evaluate real SH (INRIA convention, +0.5 offset, no clamp) up to ``degree``.

    coeffs: [N, K, 3] with K >= (degree+1)^2; dirs: [N, 3] unit view directions (camera -> point).
    Returns colours [N, 3]. One batched product of the basis with the coefficients: indexing
    coefficient by coefficient would make autograd write a full-size zero gradient per index.
    """
    basis = sh_basis(dirs, degree)  # [N, B]
    b = basis.shape[1]
    return torch.bmm(basis[:, None, :], coeffs[:, :b]).squeeze(1) + 0.5


@dataclass
class Activated:
    """Activated Gaussian attributes, ready for ``rasterize``."""

    means: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] unit wxyz
    scales: Tensor  # [N, 3] positive
    opacities: Tensor  # [N] in (0, 1)
    staticness: Tensor  # [N] in (0, 1)


def activate(params: Gaussians) -> Activated:
    return Activated(
        means=params["means"],
        quats=torch.nn.functional.normalize(params["quats"], dim=-1),
        scales=torch.exp(params["scales"]),
        opacities=torch.sigmoid(params["opacities"]),
        staticness=torch.sigmoid(params["staticness"]),
    )


def colors_from_sh(params: Gaussians, cam_center: Tensor, degree: int | None = None) -> Tensor:
    """View-dependent colours [N, 3] for a camera centred at ``cam_center`` [3] (world)."""
    max_degree = sh_degree_of(params)
    degree = max_degree if degree is None else min(degree, max_degree)
    if degree == 0:
        return sh0_to_rgb(params["sh0"][:, 0])
    coeffs = torch.cat([params["sh0"], params["shN"][:, : (degree + 1) ** 2 - 1]], dim=1)
    dirs = torch.nn.functional.normalize(params["means"] - cam_center, dim=-1)
    return eval_sh(coeffs, dirs, degree)


def logit(x: Tensor | float, eps: float = 1e-6) -> Tensor:
    x = torch.as_tensor(x).clamp(eps, 1 - eps)
    return torch.log(x) - torch.log1p(-x)


def new_params(
    means: Tensor,
    rgb: Tensor,
    scales: Tensor,
    *,
    quats: Tensor | None = None,
    opacity: float | Tensor = 0.1,
    staticness: float | Tensor = 1.0 - 1e-3,
    sh_degree: int = 0,
    log_scales: bool = False,
) -> Gaussians:
    """Raw parameters from activated values. means [N,3], rgb [N,3] in [0,1], scales [N,3] > 0
    (or already their logs, with ``log_scales``)."""
    n = means.shape[0]
    dev, dt = means.device, means.dtype
    if quats is None:
        quats = torch.zeros(n, 4, device=dev, dtype=dt)
        quats[:, 0] = 1.0
    k = num_sh_bases(sh_degree)
    return {
        "means": means.clone(),
        "scales": (scales if log_scales else torch.log(scales)).to(dt).clone(),
        "quats": quats.to(dt).clone(),
        "opacities": logit(torch.as_tensor(opacity, dtype=dt, device=dev).expand(n)).clone(),
        "sh0": rgb_to_sh0(rgb).to(dt).reshape(n, 1, 3).clone(),
        "shN": torch.zeros(n, k - 1, 3, device=dev, dtype=dt),
        "staticness": logit(torch.as_tensor(staticness, dtype=dt, device=dev).expand(n)).clone(),
    }


def check_params(params: Gaussians) -> int:
    """Validate shapes of a parameter dict; returns N."""
    missing = [k for k in PARAM_NAMES if k not in params]
    if missing:
        raise ValueError(f"Gaussian parameters lack {missing}")
    n = params["means"].shape[0]
    expected = {
        "means": (n, 3),
        "scales": (n, 3),
        "quats": (n, 4),
        "opacities": (n,),
        "staticness": (n,),
    }
    for k, shape in expected.items():
        if tuple(params[k].shape) != shape:
            raise ValueError(f"params[{k!r}] has shape {tuple(params[k].shape)}, expected {shape}")
    if params["sh0"].shape != (n, 1, 3) or params["shN"].ndim != 3 or params["shN"].shape[0] != n:
        raise ValueError(
            f"sh0 {tuple(params['sh0'].shape)} / shN {tuple(params['shN'].shape)} "
            "must be [N,1,3] / [N,K-1,3]"
        )
    sh_degree_of(params)
    return n


# ---------------------------------------------------------------------------------------------
# PLY (INRIA layout + staticness)


def _ply_names(num_rest: int) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * num_rest)]
    names += [
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
        "staticness",
    ]
    return names


def save_ply(params: Gaussians, path: str | Path) -> None:
    """Write ``params`` as an INRIA 3DGS binary PLY with an extra ``staticness`` (logit)
    property."""
    from plyfile import PlyData, PlyElement

    n = check_params(params)
    p = {
        k: v.detach().cpu().to(torch.float32).numpy() for k, v in params.items() if k in PARAM_NAMES
    }
    num_rest = p["shN"].shape[1]
    cols = [
        p["means"],
        np.zeros((n, 3), np.float32),
        p["sh0"].reshape(n, 3),
        p["shN"].transpose(0, 2, 1).reshape(n, 3 * num_rest),  # channel-major, like INRIA
        p["opacities"].reshape(n, 1),
        p["scales"],
        p["quats"],
        p["staticness"].reshape(n, 1),
    ]
    data = np.concatenate(cols, axis=1).astype(np.float32)
    names = _ply_names(num_rest)
    vertex = np.empty(n, dtype=[(name, "f4") for name in names])
    for i, name in enumerate(names):
        vertex[name] = data[:, i]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], text=False).write(str(tmp))


def load_ply(path: str | Path, device: str | torch.device = "cpu") -> Gaussians:
    """Read an INRIA-layout PLY (``staticness`` optional: absent means fully static)."""
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
    except Exception as e:  # plyfile raises several types for malformed files
        raise ValueError(f"{path} is not a readable PLY file ({e})") from e
    names = [p.name for p in v.properties]
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
    required += [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    missing = [r for r in required if r not in names]
    if missing:
        raise ValueError(f"{path} is not an INRIA 3DGS PLY: missing properties {missing}")
    n = len(v.data)

    def col(name: str) -> np.ndarray:
        return np.asarray(v[name], dtype=np.float32)

    rest = sorted(
        (nm for nm in names if nm.startswith("f_rest_")), key=lambda s: int(s.split("_")[-1])
    )
    if len(rest) % 3:
        raise ValueError(f"{path}: {len(rest)} f_rest properties is not a multiple of 3")
    num_rest = len(rest) // 3
    shn = np.stack([col(nm) for nm in rest], axis=1) if rest else np.zeros((n, 0), np.float32)
    shn = shn.reshape(n, 3, num_rest).transpose(0, 2, 1)
    static = col("staticness") if "staticness" in names else np.full(n, 20.0, np.float32)
    out = {
        "means": np.stack([col("x"), col("y"), col("z")], 1),
        "scales": np.stack([col(f"scale_{i}") for i in range(3)], 1),
        "quats": np.stack([col(f"rot_{i}") for i in range(4)], 1),
        "opacities": col("opacity"),
        "sh0": np.stack([col(f"f_dc_{i}") for i in range(3)], 1).reshape(n, 1, 3),
        "shN": np.ascontiguousarray(shn),
        "staticness": static,
    }
    params = {k: torch.from_numpy(np.ascontiguousarray(a)).to(device) for k, a in out.items()}
    check_params(params)
    return params


def covariances(quats: Tensor, scales: Tensor) -> Tensor:
    """3D covariances R diag(s^2) R^T [N, 3, 3] from wxyz quats [N, 4] and scales [N, 3]."""
    R = quat_to_rotmat(quats)
    return R @ torch.diag_embed(scales**2) @ R.transpose(-1, -2)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [N, 3, 3] from wxyz quaternions [N, 4] (normalised here)."""
    q = torch.nn.functional.normalize(quats, dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))
