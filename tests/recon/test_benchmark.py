import argparse
import json

import cv2
import numpy as np

from recon import benchmark
from tests.recon.panclip import pan_clip


def test_cameras_benchmark_on_a_tiny_davis_root(tmp_path):
    frames, _, _, masks = pan_clip(n=6, subject_frac=0.3)
    for d in ("JPEGImages/480p/pan", "Annotations/480p/pan"):
        (tmp_path / "davis" / d).mkdir(parents=True)
    for i, (f, m) in enumerate(zip(frames, masks)):
        cv2.imwrite(
            str(tmp_path / f"davis/JPEGImages/480p/pan/{i:05d}.jpg"),
            cv2.cvtColor(f, cv2.COLOR_RGB2BGR),
        )
        cv2.imwrite(
            str(tmp_path / f"davis/Annotations/480p/pan/{i:05d}.png"), m.astype(np.uint8) * 255
        )
    parser = argparse.ArgumentParser()
    benchmark.add_arguments(parser)
    args = parser.parse_args(
        [
            "--davis-root",
            str(tmp_path / "davis"),
            "--out",
            str(tmp_path / "out"),
            "--synthetic",
            "0",
            "--timing-frames",
            "0",
            "--quiet",
        ]
    )
    benchmark.run(args)
    res = json.loads((tmp_path / "out/results.json").read_text())
    row = res["sequences"]["pan"]
    assert set(row) >= {"path", "registered", "frames", "points", "reproj_px", "f_over_w", "cpu_s"}
    assert row["frames"] == 6 and row["every_frame_posed"] is True
    assert row["path"] in ("incremental", "fixed_focal", "global", "rotation_only")
    report = (tmp_path / "out/report.md").read_text()
    assert "| pan |" in report
