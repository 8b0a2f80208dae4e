"""Mask metrics exactly as DESIGN.md defines them.

Per frame, at the ground-truth resolution, with dynamic = positive: Acc = (TP+TN)/all,
IoU = TP/(TP+FP+FN), Pre = TP/(TP+FP), Rec = TP/(TP+FN). A 0/0 ratio counts as 1 when the frame
has no ground-truth positive and no predicted positive, else 0. Means are taken over the frames of
a sequence, then over sequences, and reported in percent.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

METRICS = ("acc", "iou", "pre", "rec")


def _ratio(num: int, den: int, empty: bool) -> float:
    if den == 0:
        return 1.0 if empty else 0.0
    return num / den


def frame_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """pred, gt [H, W] bool (True = dynamic) -> {"acc", "iou", "pre", "rec"} as fractions in
    [0, 1]."""
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(
            f"frame_metrics: pred {pred.shape} and gt {gt.shape} must be the same [H, W]"
        )
    pred = pred.astype(bool)
    gt = gt.astype(bool)
    tp = int(np.count_nonzero(pred & gt))
    fp = int(np.count_nonzero(pred & ~gt))
    fn = int(np.count_nonzero(~pred & gt))
    tn = pred.size - tp - fp - fn
    empty = not gt.any() and not pred.any()
    return {
        "acc": (tp + tn) / pred.size,
        "iou": _ratio(tp, tp + fp + fn, empty),
        "pre": _ratio(tp, tp + fp, empty),
        "rec": _ratio(tp, tp + fn, empty),
    }


def sequence_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """pred, gt [N, H, W] bool -> per-frame metrics averaged over frames, in percent."""
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(
            f"sequence_metrics: pred {pred.shape} and gt {gt.shape} must be the same [N, H, W]"
        )
    if len(pred) == 0:
        raise ValueError("sequence_metrics: no frames")
    per_frame = [frame_metrics(p, g) for p, g in zip(pred, gt)]
    return {k: 100.0 * float(np.mean([m[k] for m in per_frame])) for k in METRICS}


def mean_metrics(
    per_sequence: Mapping[str, Mapping[str, float]] | Iterable[Mapping[str, float]],
) -> dict[str, float]:
    """Mean over sequences of per-sequence metrics (already in percent)."""
    items = list(per_sequence.values()) if isinstance(per_sequence, Mapping) else list(per_sequence)
    if not items:
        raise ValueError("mean_metrics: no sequences")
    return {k: float(np.mean([m[k] for m in items])) for k in METRICS}
