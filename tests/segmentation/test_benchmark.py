import argparse
import json
import os
from pathlib import Path

import numpy as np
import pytest

from segmentation import benchmark
from segmentation.benchmark import overlay, upsample_masks, write_mask_report

DAVIS = Path(
    os.environ.get(
        "DAVIS_ROOT", Path(__file__).resolve().parents[2].parent / "shared" / "data" / "davis2016"
    )
)


def test_upsample_and_overlay():
    m = np.zeros((2, 4, 6), bool)
    m[:, 1:3, 2:4] = True
    up = upsample_masks(m, 12, 8)
    assert up.shape == (2, 8, 12) and up.dtype == bool
    assert up[:, 3:5, 5:7].all() and not up[:, 0, 0].any()
    frame = np.full((8, 12, 3), 100, np.uint8)
    img = overlay(frame, up[0], None)
    assert img.shape == frame.shape and img.dtype == np.uint8
    assert img[4, 6, 0] > 150 and img[0, 0, 0] == 100  # tinted red inside the prediction only
    img = overlay(frame, up[0], up[0])
    assert (img[..., 1] == 255).any()  # the ground-truth outline is drawn


def test_report_table(tmp_path):
    m = {"acc": 90.0, "iou": 50.0, "pre": 60.0, "rec": 70.0}
    res = {
        "sequences": {
            "a": {"frames": 5, "coarse": m, "refined": m, "baseline": m, "masks_cpu_s_per_50": 12.0}
        },
        "mean": {"coarse": m, "refined": m, "baseline": m},
        "masks_cpu_s_per_50_mean": 12.0,
        "geometry_note": "test",
        "overlays": ["overlays/a_00000.jpg"],
    }
    write_mask_report(tmp_path / "report.md", res)
    text = (tmp_path / "report.md").read_text()
    assert (
        "| a | 5 | 90.0 | 50.0 | 60.0 | 70.0 |" in text
        and "**mean**" in text
        and "a_00000.jpg" in text
    )


def test_arguments_and_bad_root(tmp_path):
    p = argparse.ArgumentParser()
    benchmark.add_arguments(p)
    args = p.parse_args(["--davis-root", str(tmp_path), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="JPEGImages"):
        benchmark.run(args)


@pytest.mark.davis
@pytest.mark.slow
def test_benchmark_runs_on_a_short_davis_clip(tmp_path):
    if not (DAVIS / "JPEGImages" / "480p" / "car-shadow").is_dir():
        pytest.skip(f"DAVIS not found at {DAVIS}")
    p = argparse.ArgumentParser()
    benchmark.add_arguments(p)
    out = tmp_path / "masks"
    args = p.parse_args(
        [
            "--davis-root",
            str(DAVIS),
            "--sequences",
            "car-shadow",
            "--out",
            str(out),
            "--quiet",
            "--set",
            "max_frames=8",
            "--set",
            "overlays=1",
        ]
    )
    benchmark.run(args)
    res = json.loads((out / "results.json").read_text())
    for kind in ("coarse", "refined", "baseline"):
        m = res["mean"][kind]
        assert set(m) == {"acc", "iou", "pre", "rec"} and all(0 <= v <= 100 for v in m.values())
    seq = res["sequences"]["car-shadow"]
    assert seq["frames"] == 8 and seq["refined"]["iou"] > 20  # the car is found
    assert (out / "report.md").is_file() and (out / res["overlays"][0]).is_file()


class _Video:
    def __init__(self, n, width, height):
        self.n, self.width, self.height = n, width, height

    def __len__(self):
        return self.n


def test_cached_geometry_of_other_frames_is_refused(tmp_path):
    from recon.types import Cameras, Depth, Tracks

    n, w, h = 4, 16, 8
    K = np.tile(np.array([[10.0, 0, 8], [0, 10.0, 4], [0, 0, 1]]), (n, 1, 1))
    cams = Cameras(K=K, T_cam_world=np.tile(np.eye(4), (n, 1, 1)), width=w, height=h)
    tracks = Tracks(xy=np.zeros((n, 3, 2), np.float32), visible=np.ones((n, 3), bool))
    depth = Depth(depth=np.ones((n, h, w), np.float32), confidence=np.ones((n, h, w), np.float32))
    benchmark._check_cached(tmp_path, _Video(n, w, h), tracks, cams, depth)  # consistent: no error
    with pytest.raises(SystemExit, match="cached geometry is for \\[4\\] frames"):
        benchmark._check_cached(tmp_path, _Video(n + 2, w, h), tracks, cams, depth)
    with pytest.raises(SystemExit, match="delete"):
        benchmark._check_cached(tmp_path, _Video(n, 2 * w, 2 * h), tracks, cams, None)
