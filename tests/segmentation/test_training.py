import numpy as np
import pytest
import torch

from segmentation.network import NetworkConfig
from segmentation.synthdata import TrainingWindow
from segmentation.training import (
    SegmenterTrainConfig,
    _lr_at,
    collate,
    evaluate,
    loss_fn,
    train_segmenter,
)


def _toy_windows(n=6, k=60, t=6, c=32, seed=0):
    """Windows where the label is readable from one channel (a residual) plus noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        label = rng.random(k) < 0.3
        traj = rng.normal(0, 0.3, (k, t, c)).astype(np.float32)
        traj[:, :, 19] += 2.0 * label[:, None]  # res_h1 channel
        out.append(
            TrainingWindow(
                traj,
                np.ones((k, t), bool),
                rng.normal(size=(k, 16)).astype(np.float32),
                label,
                np.zeros((k, t, 2), np.float32),
                np.arange(t),
                t // 2,
                {"seed": i},
            )
        )
    return out


def test_collate_pads_and_samples():
    wins = _toy_windows(n=2)
    wins[1] = TrainingWindow(
        *[
            getattr(wins[1], f)[:20]
            if f in ("traj", "visible", "sem", "label", "xy")
            else getattr(wins[1], f)
            for f in ("traj", "visible", "sem", "label", "xy", "frames", "ref", "info")
        ]
    )
    b = collate(wins, max_tracks=50, rng=np.random.default_rng(0))
    assert b["traj"].shape == (2, 50, 6, 32) and b["mask"].sum(1).tolist() == [50, 20]
    full = collate(wins, max_tracks=10**6, rng=None, augment=False)
    assert full["mask"].sum().item() == 80


@pytest.mark.slow
def test_short_training_learns_a_readable_label():
    wins = _toy_windows()
    cfg = SegmenterTrainConfig(
        steps=60,
        batch_windows=2,
        max_tracks=40,
        warmup=5,
        eval_every=60,
        lr=3e-3,
        network=NetworkConfig(dim=32, clusters=4, sem_dim=16),
    )
    model, hist = train_segmenter(cfg, wins[:4], wins[4:], progress=False)
    ev = evaluate(model, wins[4:], threshold=0.5)
    assert ev["ap"] > 0.9 and ev["iou"] > 0.6, ev
    assert hist["val"][-1]["step"] == 60
    # deterministic for a given seed
    model2, _ = train_segmenter(cfg, wins[:4], wins[4:], progress=False)
    b = collate(wins[4:], 10**6, None, augment=False)
    with torch.no_grad():
        assert torch.allclose(
            model(b["traj"], b["visible"], b["sem"], b["mask"]),
            model2(b["traj"], b["visible"], b["sem"], b["mask"]),
        )


def test_schedule_and_loss_mask():
    cfg = SegmenterTrainConfig(steps=100, warmup=10, lr=1.0, min_lr=0.0)
    assert _lr_at(0, cfg) == 0.1 and _lr_at(9, cfg) == 1.0 and abs(_lr_at(100, cfg)) < 1e-9
    batch = {"label": torch.tensor([[1.0, 0.0]]), "mask": torch.tensor([[True, False]])}
    logits = torch.tensor([[10.0, 10.0]])  # the padded (wrong) entry must not count
    assert loss_fn(logits, batch).item() < 1e-3
