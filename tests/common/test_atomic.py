import json

import numpy as np
import pytest

from common.atomic import (
    atomic_dir,
    atomic_path,
    atomic_write_image,
    atomic_write_json,
    read_json,
    remove_leftovers,
)


def test_atomic_path_keeps_old_file_on_error(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    assert target.read_text() == "old"
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_dir_replaces_whole_folder(tmp_path):
    target = tmp_path / "d"
    target.mkdir()
    (target / "stale").write_text("x")
    with atomic_dir(target) as tmp:
        (tmp / "new").write_text("y")
    assert sorted(p.name for p in target.iterdir()) == ["new"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_json_numpy_and_errors(tmp_path):
    atomic_write_json(tmp_path / "m.json", {"a": np.float32(1.5), "b": np.arange(3)})
    assert read_json(tmp_path / "m.json") == {"a": 1.5, "b": [0, 1, 2]}
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json"):
        read_json(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="none.json"):
        read_json(tmp_path / "none.json")
    json.loads((tmp_path / "m.json").read_text())


def test_write_mask_png(tmp_path):
    import cv2

    mask = np.zeros((4, 5), bool)
    mask[1, 2] = True
    atomic_write_image(tmp_path / "m.png", mask)
    back = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert back.shape == (4, 5) and back[1, 2] == 255 and back.sum() == 255


def test_outputs_get_normal_permissions(tmp_path):
    import os

    atomic_write_json(tmp_path / "p.json", {})
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "p.json").stat().st_mode & 0o777 == 0o666 & ~mask
    with atomic_dir(tmp_path / "d") as tmp:
        (tmp / "x").write_text("1")
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o777 & ~mask


def test_remove_leftovers_of_killed_writers(tmp_path):
    # what a process killed inside atomic_path / atomic_dir leaves behind, beside real outputs
    (tmp_path / ".train-ab.pt.x1y2z3w4.tmp").write_bytes(b"half a checkpoint")
    (tmp_path / ".renders.k3j4_5l6.tmp").mkdir()
    (tmp_path / ".renders.k3j4_5l6.tmp" / "00000.png").write_bytes(b"png")
    (tmp_path / ".masks.old").mkdir()
    keep = [
        tmp_path / "metrics.json",
        tmp_path / "train-ab.pt",
        tmp_path / "renders" / "00000.png",
        tmp_path / ".notes.tmp",  # not a name the writers give
        tmp_path / ".backup.old",  # atomic_dir sets aside folders only
        tmp_path / "sub" / ".x.abcdefgh.tmp",  # not recursive
    ]
    for k in keep:
        k.parent.mkdir(exist_ok=True)
        k.write_bytes(b"kept")
    removed = remove_leftovers(tmp_path)
    assert {p.name for p in removed} == {
        ".train-ab.pt.x1y2z3w4.tmp",
        ".renders.k3j4_5l6.tmp",
        ".masks.old",
    }
    assert sorted(p for p in tmp_path.rglob("*") if p.is_file()) == sorted(keep)
    assert remove_leftovers(tmp_path) == [] and remove_leftovers(tmp_path / "absent") == []
    # the real writers' names match (which is why no other process may write there meanwhile)
    with pytest.raises(FileNotFoundError), atomic_path(tmp_path / "a.txt") as tmp:
        tmp.write_text("a")
        assert remove_leftovers(tmp_path) == [tmp]
    with pytest.raises(FileNotFoundError), atomic_dir(tmp_path / "d") as tmp:
        assert remove_leftovers(tmp_path) == [tmp]
    assert not (tmp_path / "a.txt").exists() and not (tmp_path / "d").exists()
