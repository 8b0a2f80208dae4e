"""COLMAP interchange: write ``Cameras`` + ``SparsePoints`` as a COLMAP text model, read text or
binary models back.

COLMAP's conventions match ours: ``cam_from_world`` is our ``T_cam_world`` (OpenCV axes) and the
centre of the top-left pixel is at (0.5, 0.5), so no coordinate changes are needed. Frames with the
same intrinsics share one camera (SIMPLE_PINHOLE when fx == fy, else PINHOLE).

    write_colmap_text(out / "colmap/sparse/0", cameras, points)
    cameras, points = read_colmap(out / "colmap/sparse/0")
"""

from __future__ import annotations

import re
from pathlib import Path

# load OpenCV before pycolmap: the other order breaks cv2's PNG writer (zlib clash)
import cv2  # noqa: F401
import numpy as np

from common.atomic import atomic_dir
from recon.types import Cameras, SparsePoints

_PINHOLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"}


def rotmat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:  # [3, 3] -> [4] (w, x, y, z), w >= 0
    """Unit quaternion of a rotation matrix (Shepperd's method, numerically stable)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:  # [4] -> [3, 3]
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _camera_line(cam_id: int, K: np.ndarray, width: int, height: int) -> str:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(fx - fy) <= 1e-9 * max(abs(fx), 1.0):
        return f"{cam_id} SIMPLE_PINHOLE {width} {height} {fx:.17g} {cx:.17g} {cy:.17g}"
    return f"{cam_id} PINHOLE {width} {height} {fx:.17g} {fy:.17g} {cx:.17g} {cy:.17g}"


def write_colmap_text(
    folder: str | Path, cameras: Cameras, points: SparsePoints | None = None
) -> None:
    """Write ``cameras.txt``, ``images.txt`` and ``points3D.txt`` into ``folder`` (atomically, as a
    whole).

    Image ids are 1..N in frame order, point ids 1..P in ``points`` order. Observations in
    ``points`` (``obs_frame``/``obs_point``/``obs_xy``) become the 2D points and tracks; without
    them, tracks are empty (COLMAP reads such a model; the points are then only a cloud).
    """
    n = len(cameras)
    if n == 0:
        raise ValueError("write_colmap_text: no cameras to write")
    skew = np.abs(cameras.K[:, 0, 1]).max()
    if skew > 1e-9:
        raise ValueError(f"write_colmap_text: K has skew {skew}; COLMAP pinhole models have none")
    names = cameras.names if cameras.names else [f"{i:05d}.png" for i in range(n)]
    points = points if points is not None else SparsePoints.empty()

    # one COLMAP camera per distinct K
    cam_ids: list[int] = []
    cam_lines: list[str] = []
    distinct: list[np.ndarray] = []
    for K in cameras.K:
        for j, D in enumerate(distinct):
            if np.allclose(K, D, rtol=1e-12, atol=1e-9):
                cam_ids.append(j + 1)
                break
        else:
            distinct.append(K)
            cam_ids.append(len(distinct))
            cam_lines.append(_camera_line(len(distinct), K, cameras.width, cameras.height))

    # 2D points per image and the (image id, 2D index) track of every 3D point
    per_image: list[list[str]] = [[] for _ in range(n)]
    tracks: list[list[str]] = [[] for _ in range(len(points))]
    if points.obs_frame is not None:
        order = np.lexsort((points.obs_point, points.obs_frame))
        for m in order:
            f, p = int(points.obs_frame[m]), int(points.obs_point[m])
            if not 0 <= f < n:
                raise ValueError(
                    f"write_colmap_text: observation of frame {f} but there are {n} cameras"
                )
            x, y = points.obs_xy[m]
            tracks[p].append(f"{f + 1} {len(per_image[f])}")
            per_image[f].append(f"{x:.9g} {y:.9g} {p + 1}")

    image_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {n}",
    ]
    for i in range(n):
        T = cameras.T_cam_world[i]
        q = rotmat_to_quat_wxyz(T[:3, :3])
        t = T[:3, 3]
        name = names[i]
        if re.search(r"\s", name):
            raise ValueError(
                f"write_colmap_text: frame name {name!r} contains "
                "whitespace, which COLMAP text files cannot hold"
            )
        image_lines.append(
            " ".join(f"{v:.17g}" for v in (*q, *t)).join([f"{i + 1} ", f" {cam_ids[i]} {name}"])
        )
        image_lines.append(" ".join(per_image[i]))

    point_lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points)}",
    ]
    for p in range(len(points)):
        x, y, z = points.xyz[p]
        r, g, b = (int(c) for c in points.rgb[p])
        head = f"{p + 1} {x:.17g} {y:.17g} {z:.17g} {r} {g} {b} {points.error[p]:.9g}"
        point_lines.append(" ".join([head, *tracks[p]]))

    cam_text = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cam_lines)}",
        *cam_lines,
    ]
    with atomic_dir(folder) as tmp:
        (tmp / "cameras.txt").write_text("\n".join(cam_text) + "\n")
        (tmp / "images.txt").write_text("\n".join(image_lines) + "\n")
        (tmp / "points3D.txt").write_text("\n".join(point_lines) + "\n")


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


_PYCOLMAP_LOG_SET = False


def load_pycolmap():
    """The ``pycolmap`` module, its log (glog) sent to stderr at warning level and up instead of
    to ``*.INFO`` / ``*.WARNING`` files in the system temp folder, which glog writes by default."""
    import pycolmap

    global _PYCOLMAP_LOG_SET
    if not _PYCOLMAP_LOG_SET:
        pycolmap.logging.logtostderr = True
        pycolmap.logging.minloglevel = max(int(pycolmap.logging.minloglevel), 1)
        _PYCOLMAP_LOG_SET = True
    return pycolmap


def read_colmap(folder: str | Path) -> tuple[Cameras, SparsePoints]:
    """Read a COLMAP model (text or binary) into ``Cameras`` (frames sorted by image name) + points.

    Images without a pose are skipped. Lens distortion is not represented in ``Cameras``: when the
    model has non-zero distortion it is recorded in ``info["distortion"]`` and otherwise ignored.
    All cameras must share one image size.
    """
    pycolmap = load_pycolmap()

    folder = Path(folder)
    if not any((folder / f"cameras.{ext}").is_file() for ext in ("txt", "bin")):
        raise FileNotFoundError(f"{folder} holds no COLMAP model (cameras.txt or cameras.bin)")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError with a C++ message
        raise ValueError(
            f"{folder}: cannot read the COLMAP model ({e}); re-export it from COLMAP"
        ) from e

    images = [img for img in rec.images.values() if img.has_pose]
    if not images:
        raise ValueError(f"{folder}: the COLMAP model has no registered images")
    images.sort(key=lambda im: _natural_key(im.name))
    sizes = {(rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height) for im in images}
    if len(sizes) != 1:
        raise ValueError(
            f"{folder}: images of several sizes {sorted(sizes)}; one size per scene is supported"
        )
    width, height = sizes.pop()

    Ks, Ts, distortion = [], [], {}
    for im in images:
        cam = rec.cameras[im.camera_id]
        Ks.append(np.asarray(cam.calibration_matrix(), dtype=np.float64))
        T = np.eye(4)
        T[:3, :] = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        Ts.append(T)
        extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
        if cam.model_name not in _PINHOLE_MODELS and any(abs(v) > 0 for v in extra):
            distortion[str(im.camera_id)] = {"model": cam.model_name, "extra_params": extra}
    info: dict = {"source": str(folder)}
    if distortion:
        info["distortion"] = distortion
        info["note"] = "lens distortion of the COLMAP model is ignored (pinhole K only)"
    cameras = Cameras(
        np.stack(Ks), np.stack(Ts), int(width), int(height), [im.name for im in images], info
    )

    points = points_from_reconstruction(rec, {im.image_id: i for i, im in enumerate(images)})
    return cameras, points


def points_from_reconstruction(rec, frame_of: dict[int, int]) -> SparsePoints:
    """The 3D points of a ``pycolmap.Reconstruction`` with their observations in the frames
    ``frame_of`` maps image ids to (observations in other images are left out)."""
    ids = sorted(rec.points3D.keys())
    xyz = np.zeros((len(ids), 3))
    rgb = np.zeros((len(ids), 3), np.uint8)
    err = np.zeros(len(ids))
    of, op, oxy = [], [], []
    for p, pid in enumerate(ids):
        pt = rec.points3D[pid]
        xyz[p], rgb[p], err[p] = pt.xyz, pt.color, max(pt.error, 0.0)
        for el in pt.track.elements:
            f = frame_of.get(el.image_id)
            if f is not None:
                of.append(f)
                op.append(p)
                oxy.append(rec.images[el.image_id].points2D[el.point2D_idx].xy)
    return SparsePoints(
        xyz,
        rgb,
        err,
        np.array(of, np.int64),
        np.array(op, np.int64),
        np.array(oxy, np.float32).reshape(-1, 2),
    )
