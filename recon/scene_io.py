"""Scene input: turn what a user points at (frames, a DAVIS sequence, images/ + masks/, a video
file, a COLMAP project) into a ``Video`` at the working resolution, plus reusable cameras when
present.

Accepted forms of ``path`` (see DESIGN.md, "SCENE may be"):

- a folder of frames (``*.jpg``, ``*.png``, ``*.tif``, ``*.webp``, ``*.bmp``; natural sort by name,
  so ``f2`` < ``f10``);
- a DAVIS-style root with ``sequence`` set (``ROOT/JPEGImages/480p/<seq>``, ground-truth masks from
  ``ROOT/Annotations/480p/<seq>`` when present), or the ``JPEGImages/<res>/<seq>`` folder itself;
- a folder with ``images/`` and optional ``masks/`` (one mask per frame, same stem, any size that
  matches the frames; COLMAP-style ``<frame name>.png`` also accepted);
- a video file (anything OpenCV can decode);
- any of the folder forms with a COLMAP model in ``sparse/0`` or ``colmap/sparse/0`` (text or
  binary): its cameras are reused, scaled to the working resolution.

Frames are RGB uint8. Grayscale, RGBA and 16-bit images are converted (with a note in
``Scene.notes``); floating-point or otherwise unconvertible images are refused with an error that
names the file and the fix.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from recon.types import Cameras, SparsePoints, Video

# what OpenCV decodes as still images
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".bmp")
VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".gif")
COLMAP_MODEL_DIRS = ("sparse/0", "colmap/sparse/0", "sparse")
MASK_DIRS = ("masks", "Annotations")
_EXT_LIST = ", ".join(f"*{e}" for e in IMAGE_EXTS)


class SceneError(ValueError):
    """Input that cannot be turned into a scene; the message names the file and the fix."""


@dataclass
class SceneConfig:
    sequence: str | None = None  # DAVIS sequence name when the path is a DAVIS root
    resolution: str = "480p"  # DAVIS resolution folder (JPEGImages/<resolution>/<sequence>)
    start: int = 0  # first frame (index into the sorted frames, before stride)
    stride: int = 1  # keep every stride-th frame
    max_frames: int = 0  # keep at most this many frames after stride (0 = all)
    width: int = 427  # working width in pixels; height follows the aspect ratio (0 = source size)
    load_masks: bool = True  # read ground-truth / user masks when the scene has them
    use_colmap: bool = True  # reuse cameras of a COLMAP model found in the scene folder


@dataclass
class Scene:
    video: Video  # frames at the working resolution (+ masks, + full-resolution masks)
    cameras: Cameras | None = None  # from an existing COLMAP model, at the working resolution
    points: SparsePoints | None = None  # that model's points
    notes: list[str] = field(default_factory=list)  # conversions and choices made while loading


def load_scene(path: str | Path, cfg: SceneConfig | None = None, **overrides) -> Scene:
    """Load a scene in any of the forms listed in the module docstring.

    ``overrides`` replace fields of ``cfg``
    (e.g. ``load_scene(root, sequence="dog", max_frames=20)``).
    """
    cfg = replace(cfg or SceneConfig(), **overrides)
    if cfg.stride < 1 or cfg.start < 0 or cfg.max_frames < 0 or cfg.width < 0:
        raise SceneError(
            f"SceneConfig: stride >= 1, start >= 0, max_frames >= 0, width >= 0 (got {cfg})"
        )
    path = Path(path).expanduser()
    if not path.exists():
        raise SceneError(
            f"{path} does not exist; pass a folder of frames, "
            "a DAVIS root with a sequence, or a video file"
        )
    notes: list[str] = []
    if path.is_file():
        if path.suffix.lower() in IMAGE_EXTS:
            raise SceneError(
                f"{path} is a single image; pass the folder that holds all the frames of the clip"
            )
        return _load_video_file(path, cfg, notes)

    frames_dir, masks_dir, colmap_root = _resolve_folder(path, cfg, notes)
    every_frame = _list_images(frames_dir, notes)
    files = _select(every_frame, cfg, frames_dir)
    frames, full_size = _read_frames(files, notes, cfg.width)
    gt_full = None
    if masks_dir is not None and cfg.load_masks:
        gt_full = _read_masks(masks_dir, files, full_size, notes)
        _note_unmatched_masks(masks_dir, every_frame, notes)
    video = _make_video(frames, [f.name for f in files], gt_full, full_size, str(frames_dir), None)

    cameras = points = None
    if cfg.use_colmap and colmap_root is not None:
        cameras, points, video = _attach_colmap(colmap_root, video, files, full_size, notes)
    return Scene(video, cameras, points, notes)


# ----------------------------------------------------------------------------- locating the files


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _resolve_folder(
    path: Path, cfg: SceneConfig, notes: list[str]
) -> tuple[Path, Path | None, Path | None]:
    """(frames folder, masks folder or None, folder to search for a COLMAP model or None)."""
    if (path / "JPEGImages").is_dir():  # DAVIS root
        res_dir = path / "JPEGImages" / cfg.resolution
        available = (
            sorted(p.name for p in res_dir.iterdir() if p.is_dir()) if res_dir.is_dir() else []
        )
        if not cfg.sequence:
            raise SceneError(
                f"{path} is a DAVIS-style root; choose a sequence (--sequence NAME, or pass "
                f"{res_dir}/NAME). Available: {', '.join(available) or 'none'}"
            )
        frames_dir = res_dir / cfg.sequence
        if not frames_dir.is_dir():
            raise SceneError(
                f"sequence {cfg.sequence!r} not found in {res_dir}; "
                f"available: {', '.join(available) or 'none'}"
            )
        masks_dir = path / "Annotations" / cfg.resolution / cfg.sequence
        return frames_dir, masks_dir if masks_dir.is_dir() else None, None
    if cfg.sequence:
        raise SceneError(
            f"a sequence ({cfg.sequence!r}) was given but "
            f"{path} has no JPEGImages/ folder (not a DAVIS root)"
        )
    full = path.resolve()  # "." or "../seq" inside a DAVIS tree name no parents of their own
    if full.parent.parent.name == "JPEGImages":  # ROOT/JPEGImages/<res>/<seq>
        masks_dir = full.parents[2] / "Annotations" / full.parent.name / full.name
        return path, masks_dir if masks_dir.is_dir() else None, None
    if (path / "images").is_dir():
        masks_dir = next((path / d for d in MASK_DIRS if (path / d).is_dir()), None)
        return path / "images", masks_dir, path
    return path, None, path


def _list_images(folder: Path, notes: list[str]) -> list[Path]:
    entries = [p for p in folder.iterdir() if not p.name.startswith(".")]
    images = sorted(
        (p for p in entries if p.is_file() and p.suffix.lower() in IMAGE_EXTS),
        key=lambda p: _natural_key(p.name),
    )
    others = sorted(p.name for p in entries if p.is_file() and p.suffix.lower() not in IMAGE_EXTS)
    if not images:
        videos = [n for n in others if Path(n).suffix.lower() in VIDEO_EXTS]
        hint = f" It holds a video ({videos[0]}): pass that file instead." if videos else ""
        subdirs = sorted((p.name for p in entries if p.is_dir()), key=_natural_key)
        if others:
            found = f" Found: {', '.join(others[:5])}{' ...' if len(others) > 5 else ''}."
        elif subdirs:
            found = (
                f" It holds folders ({', '.join(subdirs[:5])}{' ...' if len(subdirs) > 5 else ''}):"
                f" pass one of them, e.g. {folder / subdirs[0]}."
            )
        else:
            found = " It is empty."

        raise SceneError(f"no image frames ({_EXT_LIST}) in {folder}.{found}{hint}")
    if others:
        notes.append(
            f"ignored {len(others)} non-image file(s) in {folder}: "
            f"{', '.join(others[:3])}{' ...' if len(others) > 3 else ''}"
        )
    return images


def _select(items: list, cfg: SceneConfig, where: Path) -> list:
    chosen = items[cfg.start :: cfg.stride]
    if cfg.max_frames:
        chosen = chosen[: cfg.max_frames]
    if len(items) < 2:
        raise SceneError(
            f"{where} holds only {len(items)} frame; "
            "a scene needs at least 2 frames (a video with camera motion)"
        )
    if len(chosen) < 2:
        raise SceneError(
            f"{where}: start={cfg.start}, stride={cfg.stride}, "
            f"max_frames={cfg.max_frames} keep {len(chosen)} of {len(items)} frames; "
            "at least 2 are needed (lower the stride or start)"
        )
    return chosen


# ----------------------------------------------------------------------------- decoding


def _to_rgb8(img: np.ndarray, name: str, notes: dict[str, str]) -> np.ndarray:
    """Convert an image as decoded by OpenCV (BGR order, any depth) to RGB uint8 [H, W, 3]."""
    if img.dtype == np.uint16:
        notes.setdefault("16bit", f"16-bit images (e.g. {name}) converted to 8 bits")
        img = (img.astype(np.uint32) * 255 // 65535).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise SceneError(
            f"{name}: {img.dtype} pixels are not supported; convert the frames to 8-bit PNG or JPEG"
        )
    if img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        notes.setdefault("gray", f"grayscale frames (e.g. {name}) converted to RGB")
        return cv2.cvtColor(img.reshape(img.shape[:2]), cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 2:  # gray + alpha
        notes.setdefault("gray", f"grayscale frames (e.g. {name}) converted to RGB, alpha dropped")
        return cv2.cvtColor(np.ascontiguousarray(img[:, :, 0]), cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        if img[:, :, 3].min() < 255:
            notes.setdefault(
                "rgba",
                f"RGBA frames (e.g. {name}) have transparent pixels; "
                "alpha was dropped, colours kept",
            )
        else:
            notes.setdefault("rgba", f"RGBA frames (e.g. {name}) converted to RGB")
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise SceneError(
        f"{name}: images with shape {img.shape} are not supported; "
        "convert the frames to RGB PNG or JPEG"
    )


def _imread(path: Path) -> np.ndarray:
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise SceneError(
            f"{path} cannot be decoded as an image "
            f"(corrupt or not really {path.suffix}); re-export it or remove it"
        )
    return img


def _read_frames(
    files: list[Path], notes: list[str], width: int
) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode ``files`` into [N, H, W, 3] uint8 RGB at the working size for ``width``
    (:func:`_working_size`), and return it with the files' own (common) size (W0, H0). Each frame
    is resized as it is decoded, so that a long clip of large photos never sits in memory at full
    size (300 frames of 4K video are 7.5 GB)."""
    conv: dict[str, str] = {}
    first = _to_rgb8(_imread(files[0]), str(files[0]), conv)
    h, w = first.shape[:2]
    size = _working_size((w, h), width)
    frames = np.empty((len(files), size[1], size[0], 3), np.uint8)
    frames[0] = _to_working_size(first, size)
    for i, f in enumerate(files[1:], start=1):
        img = _to_rgb8(_imread(f), str(f), conv)
        if img.shape[:2] != (h, w):
            raise SceneError(
                f"{f} is {img.shape[1]}x{img.shape[0]} but {files[0].name} is {w}x{h}; "
                "all frames of a clip must have the same size (resize them or remove the odd ones)"
            )
        frames[i] = _to_working_size(img, size)
    notes.extend(conv.values())
    return frames, (w, h)


def _to_working_size(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``img`` [H0, W0, 3] resized to ``size`` (W, H) by area averaging (itself when it is that
    size)."""
    if (img.shape[1], img.shape[0]) == size:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def _find_mask(masks_dir: Path, frame: Path) -> Path | None:
    for cand in (frame.stem + ".png", frame.name + ".png", frame.stem + ".jpg", frame.name):
        p = masks_dir / cand
        if p.is_file():
            return p
    return None


def _read_masks(
    masks_dir: Path, files: list[Path], full_size: tuple[int, int], notes: list[str]
) -> np.ndarray:
    """[N, H0, W0] bool masks (any non-zero pixel = dynamic), one per frame, at the frames' size."""
    w, h = full_size
    out = np.empty((len(files), h, w), bool)
    missing = [f.name for f in files if _find_mask(masks_dir, f) is None]
    if missing:
        n_masks = sum(1 for p in masks_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
        raise SceneError(
            f"{masks_dir} has {n_masks} masks but no mask for "
            f"{len(missing)} of the {len(files)} frames (first: {missing[0]}, "
            f"expected {Path(missing[0]).stem}.png); add them or remove the masks folder"
        )
    for i, f in enumerate(files):
        mp = _find_mask(masks_dir, f)
        m = _imread(mp)
        if m.dtype not in (np.uint8, np.uint16) or m.ndim not in (2, 3):
            raise SceneError(
                f"{mp}: masks must be 8-bit grayscale PNGs (0 = static, 255 = dynamic)"
            )
        if m.shape[:2] != (h, w):
            raise SceneError(
                f"{mp} is {m.shape[1]}x{m.shape[0]} but the frames are {w}x{h}; "
                "masks must match the frames' size"
            )
        out[i] = _mask_pixels(m)
    notes.append(f"ground-truth masks read from {masks_dir}")
    return out


def _note_unmatched_masks(masks_dir: Path, frames: list[Path], notes: list[str]) -> None:
    """A note on the mask files that belong to no frame of the folder (a typo, another clip)."""
    used = {_find_mask(masks_dir, f) for f in frames}
    masks = sorted(
        (p for p in masks_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS),
        key=lambda p: _natural_key(p.name),
    )
    unmatched = [p.name for p in masks if p not in used]
    if unmatched:
        notes.append(
            f"ignored {len(unmatched)} mask file(s) in {masks_dir} that match no frame "
            f"(first: {unmatched[0]}; a frame's mask is named like the frame, as .png)"
        )


def _mask_pixels(m: np.ndarray) -> np.ndarray:
    """Dynamic pixels of a mask image: grey or colour > 0; with an alpha channel, only the opaque
    pixels count (a cut-out on a transparent background), or the alpha alone when the colour is
    black everywhere (a mask stored in the alpha channel)."""
    if m.ndim == 2:
        return m > 0
    colour = m[..., :3].max(axis=2) > 0
    if m.shape[2] < 4:
        return colour
    alpha = m[..., 3] > 0
    if colour.any():
        return colour & alpha
    return alpha if not alpha.all() else np.zeros(m.shape[:2], bool)


def _working_size(full_size: tuple[int, int], width: int) -> tuple[int, int]:
    w0, h0 = full_size
    if not width or width >= w0:
        return w0, h0
    return width, max(1, round(h0 * width / w0))


def _make_video(
    frames: np.ndarray,  # [N, H, W, 3] at the working size (resized as they were decoded)
    names: list[str],
    gt_full: np.ndarray | None,
    full_size: tuple[int, int],
    source: str,
    fps: float | None,
) -> Video:
    h, w = frames.shape[1:3]
    gt = None
    if gt_full is not None:
        if (w, h) == full_size:
            gt = gt_full.copy()
        else:
            gt = np.stack(
                [
                    cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
                    for m in gt_full
                ]
            )
    return Video(frames, names, gt, source, fps, gt_masks_full=gt_full, full_size=full_size)


def _load_video_file(path: Path, cfg: SceneConfig, notes: list[str]) -> Scene:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SceneError(
            f"{path} cannot be opened as a video (unknown format or codec); extract the frames, "
            f"e.g. `ffmpeg -i {path.name} frames/%05d.png`, and pass the folder"
        )
    fps = cap.get(cv2.CAP_PROP_FPS) or None
    frames, names, index = [], [], 0
    full: tuple[int, int] | None = None  # (W0, H0) of the first frame
    size: tuple[int, int] | None = None  # its working size
    conv: dict[str, str] = {}
    try:
        while True:
            take = index >= cfg.start and (index - cfg.start) % cfg.stride == 0
            ok = cap.grab()
            if not ok:
                break
            if take:
                ok, img = cap.retrieve()
                if not ok:
                    break
                rgb = _to_rgb8(img, f"{path} frame {index}", conv)
                if full is None:
                    full = (rgb.shape[1], rgb.shape[0])
                    size = _working_size(full, cfg.width)
                elif (rgb.shape[1], rgb.shape[0]) != full:
                    raise SceneError(
                        f"{path}: frame {index} changes size; re-encode the video at one size"
                    )
                # resized as it is decoded: a long clip never sits in memory at full size
                frames.append(_to_working_size(rgb, size))
                names.append(f"{index:05d}.png")
                if cfg.max_frames and len(frames) >= cfg.max_frames:
                    break
            index += 1
    finally:
        cap.release()
    notes.extend(conv.values())
    if len(frames) < 2:
        raise SceneError(
            f"{path} gave {len(frames)} frame(s) with start={cfg.start}, stride={cfg.stride}; "
            "at least 2 are needed (the file may be corrupt, or lower the start/stride)"
        )
    assert full is not None
    video = _make_video(
        np.stack(frames), names, None, full, str(path), fps if fps and fps > 0 else None
    )
    return Scene(video, None, None, notes)


# ----------------------------------------------------------------------------- COLMAP model reuse


def find_colmap_model(folder: Path) -> Path | None:
    """The first of ``sparse/0``, ``colmap/sparse/0``, ``sparse`` under ``folder`` that holds a
    model."""
    for sub in COLMAP_MODEL_DIRS:
        d = folder / sub
        if any((d / f"cameras.{ext}").is_file() for ext in ("txt", "bin")):
            return d
    return None


def _attach_colmap(
    root: Path, video: Video, files: list[Path], full_size: tuple[int, int], notes: list[str]
) -> tuple[Cameras | None, SparsePoints | None, Video]:
    from recon.colmap_io import read_colmap

    model_dir = find_colmap_model(root)
    if model_dir is None:
        return None, None, video
    cams, points = read_colmap(model_dir)
    by_name = {n: i for i, n in enumerate(cams.names)}
    # COLMAP image names may include a sub-folder ("images/00000.jpg"); match on the file name too.
    by_base = {Path(n).name: i for i, n in enumerate(cams.names)}
    idx = [by_name.get(f.name, by_base.get(f.name)) for f in files]
    keep = [i for i, j in enumerate(idx) if j is not None]
    if len(keep) < 2:
        notes.append(
            f"COLMAP model in {model_dir} matches {len(keep)} of the frames by name; not used"
        )
        return None, None, video
    if len(keep) < len(files):
        dropped = [files[i].name for i, j in enumerate(idx) if j is None]
        notes.append(
            f"{len(dropped)} frame(s) not in the COLMAP model in {model_dir} "
            f"were dropped (first: {dropped[0]})"
        )
        video = _subset_video(video, keep)
    sel = [idx[i] for i in keep]
    K = cams.K[sel]
    if (cams.width, cams.height) != full_size:
        if (
            abs(cams.width / full_size[0] - cams.height / full_size[1])
            > 1e-3 * cams.width / full_size[0]
        ):
            raise SceneError(
                f"the COLMAP model in {model_dir} is for {cams.width}x{cams.height} images "
                f"but the frames are {full_size[0]}x{full_size[1]} with another aspect ratio; "
                "remove the model or use the matching frames"
            )
    sub = Cameras(
        K,
        cams.T_cam_world[sel],
        cams.width,
        cams.height,
        [cams.names[j] for j in sel],
        dict(cams.info),
    )
    sub = sub.scaled(video.width, video.height)
    sub.names = list(video.names)
    sub.info.update({"path": "colmap_model", "source": str(model_dir)})
    notes.append(f"cameras reused from the COLMAP model in {model_dir}")
    if points is not None and points.obs_frame is not None:
        remap = -np.ones(len(cams), np.int64)
        remap[sel] = np.arange(len(sel))
        ok = remap[points.obs_frame] >= 0
        s = np.array([video.width / cams.width, video.height / cams.height], np.float32)
        points = SparsePoints(
            points.xyz,
            points.rgb,
            points.error,
            remap[points.obs_frame[ok]],
            points.obs_point[ok],
            points.obs_xy[ok] * s,
        )
    return sub, points, video


def _subset_video(video: Video, keep: list[int]) -> Video:
    return Video(
        video.frames[keep],
        [video.names[i] for i in keep],
        None if video.gt_masks is None else video.gt_masks[keep],
        video.source,
        video.fps,
        gt_masks_full=None if video.gt_masks_full is None else video.gt_masks_full[keep],
        full_size=video.full_size,
    )
