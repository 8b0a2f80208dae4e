import numpy as np
import pytest

from segmentation.metrics import frame_metrics, mean_metrics, sequence_metrics


def test_frame_metrics_hand_computed():
    # 2x4 frame: gt = left half, pred = first column + one wrong pixel on the right
    gt = np.array([[1, 1, 0, 0], [1, 1, 0, 0]], bool)
    pred = np.array([[1, 0, 0, 1], [1, 0, 0, 0]], bool)
    m = frame_metrics(pred, gt)  # TP=2, FP=1, FN=2, TN=3
    assert m["acc"] == pytest.approx(5 / 8)
    assert m["iou"] == pytest.approx(2 / 5)
    assert m["pre"] == pytest.approx(2 / 3)
    assert m["rec"] == pytest.approx(2 / 4)


def test_zero_over_zero_rule():
    empty = np.zeros((3, 3), bool)
    some = empty.copy()
    some[1, 1] = True
    # nothing in GT, nothing predicted: every ratio counts as 1
    assert frame_metrics(empty, empty) == {"acc": 1.0, "iou": 1.0, "pre": 1.0, "rec": 1.0}
    # nothing predicted but GT has a positive: precision 0/0 -> 0, recall 0/1 -> 0
    m = frame_metrics(empty, some)
    assert (m["pre"], m["rec"], m["iou"]) == (0.0, 0.0, 0.0)
    # predicted a positive on an empty GT frame: recall 0/0 -> 0, precision 0/1 -> 0
    m = frame_metrics(some, empty)
    assert (m["pre"], m["rec"], m["iou"]) == (0.0, 0.0, 0.0)
    assert m["acc"] == pytest.approx(8 / 9)


def test_mean_over_frames_then_sequences_in_percent():
    gt = np.zeros((2, 2, 2), bool)
    gt[:, 0, 0] = True
    pred = gt.copy()
    pred[1] = False  # frame 0 perfect (IoU 1), frame 1 empty prediction (IoU 0)
    a = sequence_metrics(pred, gt)
    assert a["iou"] == pytest.approx(50.0)
    assert a["acc"] == pytest.approx(100 * (1 + 3 / 4) / 2)
    b = sequence_metrics(gt, gt)
    assert b["iou"] == pytest.approx(100.0)
    # one long and one short sequence weigh the same
    assert mean_metrics({"a": a, "b": b})["iou"] == pytest.approx(75.0)
    assert mean_metrics([a, b])["pre"] == pytest.approx((50.0 + 100.0) / 2)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="same"):
        frame_metrics(np.zeros((2, 2), bool), np.zeros((2, 3), bool))
    with pytest.raises(ValueError, match="N, H, W"):
        sequence_metrics(np.zeros((2, 2), bool), np.zeros((2, 2), bool))
    with pytest.raises(ValueError):
        mean_metrics({})
