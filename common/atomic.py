"""Crash-safe file output: every writer goes through a temporary file and an atomic rename.

An interrupted process leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes owner-only files
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` when the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes owner-only folders
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


# the names atomic_path / atomic_dir give their temporary files and folders (mkstemp / mkdtemp
# add 8 characters of [a-z0-9_]), and the folder atomic_dir sets aside
_LEFTOVER = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")
_SET_ASIDE = re.compile(r"^\..+\.old$")


def remove_leftovers(folder: str | Path) -> list[Path]:
    """Delete what killed writers left directly in ``folder``: the temporary files and folders of
    :func:`atomic_path` and :func:`atomic_dir` (``.NAME.XXXXXXXX.tmp``) and the previous folder that
    :func:`atomic_dir` had set aside (``.NAME.old``). Returns what was removed. Not recursive (what
    a leftover folder holds goes with it), and only for a folder that no other process writes to."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for p in sorted(folder.iterdir()):
        is_dir = p.is_dir() and not p.is_symlink()
        if not (_LEFTOVER.match(p.name) or (is_dir and _SET_ASIDE.match(p.name))):
            continue
        if is_dir:
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(p)
    return removed


_ERRNO_HINTS = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is used up",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "the file system is read-only",
    errno.EEXIST: "a file is in the way",
    errno.ENOTDIR: "a file stands where a folder is needed",
    errno.EISDIR: "a folder stands where a file is needed",
    errno.ENAMETOOLONG: "the name is too long",
}


def describe_os_error(e: OSError) -> str:
    """What went wrong, in words, and where: ``"permission denied (OUT/.config.yaml.x.tmp)"``
    instead of ``"[Errno 13] Permission denied: 'OUT/.config.yaml.x.tmp'"``."""
    what = _ERRNO_HINTS.get(e.errno or -1) or (e.strerror or str(e)).lower()
    where = e.filename if e.filename is not None else None
    if e.filename2 is not None:
        where = f"{e.filename} -> {e.filename2}"
    return f"{what} ({where})" if where is not None else what


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def atomic_write_json(path: str | Path, obj: Any, indent: int = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def atomic_save_npz(path: str | Path, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def read_json(path: str | Path) -> Any:
    """Read JSON, with an error that names the file when it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); delete it and rerun the stage") from e


def atomic_write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB uint8 [H, W, 3] image or a uint8/bool [H, W] mask (True -> 255) as PNG/JPEG."""
    import cv2

    path = Path(path)
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    if image.dtype != np.uint8:
        raise ValueError(f"atomic_write_image({path}): expected uint8 or bool, got {image.dtype}")
    if image.ndim == 3:
        if image.shape[2] != 3:
            raise ValueError(f"atomic_write_image({path}): expected [H, W, 3], got {image.shape}")
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ext = path.suffix.lower() or ".png"
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise ValueError(f"cannot encode {path} as {ext}")
    atomic_write_bytes(path, buf.tobytes())
