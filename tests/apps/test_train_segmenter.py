"""The classifier-training command line: a tiny training run, then --validate-only on its
weights."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
APP = REPO / "apps" / "train_segmenter.py"


def run(tmp_path, *extra):
    sets = {
        "train_clips": 2,
        "val_clips": 1,
        "steps": 2,
        "batch_windows": 1,
        "warmup": 1,
        "eval_every": 2,
        "max_tracks": 32,
        "workers": 1,
        "cache": tmp_path / "cache",
        "out": tmp_path / "seg.pt",
        "network.dim": 32,
        "network.clusters": 4,
        "network.sem_dim": 16,
        "data.grid": "[24,14]",
        "data.synthetic": '{"width": 96, "height": 54}',
    }
    args = [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    return subprocess.run(
        [sys.executable, str(APP), "--quiet", *args, *extra], capture_output=True, text=True
    )


@pytest.mark.slow
def test_validate_only_rewrites_the_figures_and_keeps_the_weights(tmp_path):
    res = run(tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = tmp_path / "seg.json"
    info = json.loads(summary.read_text())
    assert info["validation_pixels"]["clips"] == 1 and "refined" in info["validation_pixels"]
    # what trained the weights: the checkout's commit and the libraries' versions
    trained = info["trained_with"]
    assert trained["versions"]["torch"] == torch.__version__ and trained["versions"]["numpy"]
    if (REPO / ".git").exists():
        assert len(trained["commit"]) == 40 and isinstance(trained["dirty"], bool)
    first = info["validation_pixels"]
    weights = torch.load(tmp_path / "seg.pt", weights_only=True)["state_dict"]
    # stale figures are replaced by recomputed ones; the training record stays
    info["validation_pixels"] = {"stale": True}
    summary.write_text(json.dumps(info))
    res = run(tmp_path, "--validate-only")
    assert res.returncode == 0, res.stderr[-2000:]
    again = json.loads(summary.read_text())
    assert again["validation_pixels"] == first and again["history"] == info["history"]
    assert again["trained_with"] == trained and again["validated_with"]["versions"]["torch"]
    payload = torch.load(tmp_path / "seg.pt", weights_only=True)
    assert payload["info"]["trained_with"] == trained
    assert payload["info"]["validation_pixels"] == first
    assert all(torch.equal(weights[k], payload["state_dict"][k]) for k in weights)


def test_validate_only_needs_weights(tmp_path):
    res = run(tmp_path, "--validate-only")
    assert res.returncode != 0 and "train the weights first" in res.stderr
