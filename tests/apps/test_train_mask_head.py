"""The mask-head training command line: a tiny training on generated clips."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from segmentation.head import load_head

REPO = Path(__file__).resolve().parents[2]
APP = REPO / "apps" / "train_mask_head.py"


@pytest.mark.slow
def test_a_tiny_training_writes_loadable_weights_and_its_record(tmp_path):
    sets = {
        "synthetic_clips": 2,
        "synthetic_frames": 2,
        "steps": 3,
        "batch": 2,
        "warmup": 1,
        "crop": "[48,96]",
        "cache": tmp_path / "cache",
        "out": tmp_path / "head.pt",
        "data.computed_tracks_share": 0.0,
        "data.estimated_depth_share": 0.0,
        "data.synthetic": '{"width": 96, "height": 54}',
    }
    args = [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    r = subprocess.run(
        [sys.executable, str(APP), "--quiet", *args], capture_output=True, text=True, env=None
    )
    assert r.returncode == 0, r.stderr
    head, info = load_head(tmp_path / "head.pt")
    assert info["steps"] == 3 and info["synthetic_frames"] == 4 and info["videos"] == []
    record = json.loads((tmp_path / "head.json").read_text())
    assert record["config"]["synthetic_clips"] == 2
    assert (tmp_path / "head.yaml").is_file()
    assert len(list((tmp_path / "cache" / "synthetic").glob("*.npz"))) == 2
    # --leave-one-out needs videos
    r = subprocess.run(
        [sys.executable, str(APP), "--quiet", *args, "--leave-one-out", str(tmp_path / "loo")],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "--davis-root" in r.stderr
