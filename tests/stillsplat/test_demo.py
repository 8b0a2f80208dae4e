"""The demo's metrics against the true static background, with and without the never-seen pixels."""

import json

import cv2
import numpy as np

from stillsplat.demo import static_truth_metrics


def test_never_seen_pixels_are_left_out_of_the_seen_psnr(tmp_path):
    rng = np.random.default_rng(0)
    n, h, w = 3, 24, 32
    truth = rng.integers(40, 200, (n, h, w, 3)).astype(np.uint8)
    render = truth.astype(int) + rng.integers(-3, 4, truth.shape)  # small error everywhere
    hidden = np.zeros((n, h, w), bool)
    hidden[:, 5:12, 8:20] = True
    render[hidden] = 255 - truth[hidden]  # and a large one where no frame sees the background
    render = np.clip(render, 0, 255).astype(np.uint8)
    (tmp_path / "renders").mkdir()
    for i in range(n):
        cv2.imwrite(str(tmp_path / "renders" / f"{i:05d}.png"), render[i][..., ::-1])
    (tmp_path / "scene.json").write_text(json.dumps({"names": [f"{i}.png" for i in range(n)]}))

    plain = static_truth_metrics(tmp_path, truth)
    full = static_truth_metrics(tmp_path, truth, hidden)
    assert "static_psnr_vs_truth_seen" not in plain
    assert full["static_psnr_vs_truth"] == plain["static_psnr_vs_truth"]
    assert full["never_seen_fraction"] == round(float(hidden.mean()), 4)
    seen = ~hidden
    expected = np.mean(
        [
            10 * np.log10(1 / np.mean(((render[i] / 255.0 - truth[i] / 255.0) ** 2)[seen[i]]))
            for i in range(n)
        ]
    )
    assert abs(full["static_psnr_vs_truth_seen"] - expected) < 2e-3
    assert full["static_psnr_vs_truth_seen"] > full["static_psnr_vs_truth"] + 10
