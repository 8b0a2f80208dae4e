import numpy as np
import pytest

from segmentation.refine import (
    PromptSegmenter,
    RefineConfig,
    RegionSegmenter,
    Sam2Segmenter,
    build_segmenter,
    refine_mask,
    refine_mask_sets,
    refine_masks,
    sam2_available,
)


class LabelSegmenter:
    """A hand-made segmenter: returns the region of a fixed label map under the query point."""

    def __init__(self, labels: np.ndarray, partition: bool = False):
        self.labels = labels
        self.partition = partition
        self.queries: list[tuple[float, float]] = []

    def set_image(self, image):
        pass

    def query_point(self, xy):
        self.queries.append(xy)
        return self.labels == self.labels[int(xy[1]), int(xy[0])]


def _two_objects():
    labels = np.zeros((20, 30), int)
    labels[2:8, 2:10] = 1  # object A, 48 px
    labels[10:18, 15:27] = 2  # object B, 96 px
    coarse = np.zeros_like(labels, bool)
    coarse[3:7, 3:8] = True  # 20 px inside A  (overlap 20/48 >= 0.3)
    coarse[12:16, 17:25] = True  # 32 px inside B (overlap 32/96 >= 0.3)
    return labels, coarse


@pytest.mark.parametrize("partition", [False, True])
def test_two_separate_objects_in_one_coarse_mask_both_recovered(partition):
    labels, coarse = _two_objects()
    seg = LabelSegmenter(labels, partition)
    assert isinstance(seg, PromptSegmenter)
    out = refine_mask(coarse, seg, beta=0.3, gamma=5, seed=0)
    assert np.array_equal(out, labels > 0)
    # each object was accepted on its first query, so exactly two queries were made
    assert len(seg.queries) == 2


def test_segment_below_beta_is_rejected():
    labels = np.zeros((20, 30), int)
    labels[0:20, 0:15] = 1  # a large region: 300 px
    coarse = np.zeros_like(labels, bool)
    coarse[5:10, 5:10] = True  # 25 px: overlap 25/300 < 0.3
    out = refine_mask(coarse, LabelSegmenter(labels), beta=0.3, gamma=5, seed=1)
    assert np.array_equal(out, coarse)
    # with a lower beta the same segment is kept
    out = refine_mask(coarse, LabelSegmenter(labels), beta=0.05, gamma=5, seed=1)
    assert np.array_equal(out, labels == 1)


def test_segment_below_gamma_is_rejected():
    labels = np.arange(20 * 30).reshape(20, 30) // 2  # regions of 2 pixels (< gamma = 5)
    coarse = np.zeros((20, 30), bool)
    coarse[4, 4] = coarse[10, 11] = True
    seg = LabelSegmenter(labels)
    out = refine_mask(coarse, seg, beta=0.3, gamma=5, seed=0)
    assert np.array_equal(out, coarse)  # nothing added although each segment is 50% inside
    assert len(seg.queries) == 2  # each rejected query removed only its own pixel
    out = refine_mask(coarse, LabelSegmenter(labels), beta=0.3, gamma=2, seed=0)
    assert out.sum() == 4


def test_final_contains_coarse_and_is_seeded():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 6, (16, 16))
    coarse = rng.random((16, 16)) > 0.8
    a = refine_mask(coarse, LabelSegmenter(labels), seed=3)
    b = refine_mask(coarse, LabelSegmenter(labels), seed=3)
    assert np.array_equal(a, b)
    assert np.all(a[coarse])


def test_partition_shortcut_gives_the_same_result():
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 4, (6, 8)).repeat(3, 0).repeat(3, 1)  # 18 x 24 blocky regions
    coarse = rng.random(labels.shape) > 0.6
    slow = refine_mask(coarse, LabelSegmenter(labels, partition=False), seed=0)
    fast_seg = LabelSegmenter(labels, partition=True)
    fast = refine_mask(coarse, fast_seg, seed=0)
    assert np.array_equal(slow, fast)


def test_max_queries_and_bad_shapes():
    labels, coarse = _two_objects()
    seg = LabelSegmenter(labels)
    out = refine_mask(coarse, seg, max_queries=1)
    assert len(seg.queries) == 1 and out.sum() > coarse.sum()
    with pytest.raises(ValueError, match="H, W"):
        refine_mask(coarse[None], seg)

    class Wrong:
        def set_image(self, image):
            pass

        def query_point(self, xy):
            return np.zeros((3, 3), bool)

    with pytest.raises(ValueError, match="shape"):
        refine_mask(coarse, Wrong())


def _two_blobs_image():
    rng = np.random.default_rng(0)
    img = np.full((60, 90, 3), (90, 140, 60), np.uint8)  # green background
    img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    img[10:30, 10:35] = (200, 40, 40)  # red object
    img[35:55, 50:80] = (40, 40, 200)  # blue object
    gt = np.zeros((60, 90), bool)
    gt[10:30, 10:35] = True
    gt[35:55, 50:80] = True
    return img, gt


def test_region_segmenter_recovers_objects_from_small_seeds():
    img, gt = _two_blobs_image()
    cfg = RefineConfig(superpixel_px=6)
    seg = build_segmenter(cfg)
    assert isinstance(seg, RegionSegmenter)
    coarse = np.zeros_like(gt)
    coarse[13:27, 13:32] = True  # 266 of the red object's 500 px
    coarse[38:52, 53:77] = True  # 336 of the blue object's 600 px
    out = refine_masks(img[None], coarse[None], seg, cfg)[0]
    iou = (out & gt).sum() / (out | gt).sum()
    assert iou > 0.9, iou
    # the ablation switch returns the coarse mask unchanged
    off = refine_masks(img[None], coarse[None], seg, RefineConfig(enabled=False))[0]
    assert np.array_equal(off, coarse)


def test_several_seed_sets_refine_as_one_call_each():
    img, gt = _two_blobs_image()
    cfg = RefineConfig(superpixel_px=6)
    frames = np.stack([img, img[::-1].copy()])
    a = np.zeros((2, *gt.shape), bool)
    a[0, 13:27, 13:32] = True
    b = np.zeros_like(a)
    b[:, 38:52, 53:77] = True  # frame 1 of `a` is empty, of `b` not
    got = refine_mask_sets(frames, [a, b], build_segmenter(cfg), cfg)
    for seeds, out in zip((a, b), got):
        np.testing.assert_array_equal(out, refine_masks(frames, seeds, build_segmenter(cfg), cfg))
    with pytest.raises(ValueError, match="disagree"):
        refine_mask_sets(frames, [a, b[:1]], build_segmenter(cfg), cfg)


def test_region_segmenter_uses_semantic_features():
    img, gt = _two_blobs_image()
    img[:] = 128  # no colour cue at all
    feats = np.zeros((2, 60, 90), np.float32)
    feats[0] = 1.0
    feats[1, gt] = 5.0  # only the semantic map separates the objects from the background
    seg = RegionSegmenter(RefineConfig(superpixel_px=6, semantic_weight=2.0))
    seg.set_image(img, features=feats)
    region = seg.query_point((20.5, 20.5))
    # superpixels cannot follow the object's outline without colour, so allow a thin leak
    assert region[gt].mean() > 0.3 and region[~gt].mean() < 0.1


def test_region_segmenter_errors():
    seg = RegionSegmenter()
    with pytest.raises(RuntimeError, match="set_image"):
        seg.query_point((1.0, 1.0))
    with pytest.raises(ValueError, match="uint8"):
        seg.set_image(np.zeros((8, 8), np.uint8))


def test_sam2_backend_requires_package_and_checkpoint(tmp_path):
    cfg = RefineConfig(
        backend="sam2", sam2_checkpoint=str(tmp_path / "missing.pt"), sam2_config="x.yaml"
    )
    assert not sam2_available(cfg)
    with pytest.raises(ValueError, match="sam2"):
        build_segmenter(cfg)


def test_sam2_backend_runs_when_configured():
    import os

    ckpt, conf = os.environ.get("SAM2_CHECKPOINT"), os.environ.get("SAM2_CONFIG")
    cfg = RefineConfig(backend="sam2", sam2_checkpoint=ckpt, sam2_config=conf)
    if not sam2_available(cfg):
        pytest.skip("sam2 package or SAM2_CHECKPOINT/SAM2_CONFIG not available")
    img, gt = _two_blobs_image()
    seg = build_segmenter(cfg)
    assert isinstance(seg, Sam2Segmenter)
    seg.set_image(img)
    m = seg.query_point((20.5, 20.5))
    assert m.shape == gt.shape and m[gt].any()


class _StubPredictor:
    """Stands in for sam2's SAM2ImagePredictor: three candidate masks per point prompt, the
    colour region under the point scored highest, an empty one and the whole image below it."""

    calls: list = []

    def __init__(self, model):
        self.model = model
        self.image = None

    def set_image(self, image):
        self.image = np.asarray(image)

    def predict(self, *, point_coords, point_labels, multimask_output):
        _StubPredictor.calls.append((point_coords.copy(), point_labels.copy(), multimask_output))
        x, y = point_coords[0]
        colour = self.image[int(y), int(x)].astype(int)
        region = (np.abs(self.image.astype(int) - colour).sum(-1) < 60).astype(np.float32)
        masks = np.stack([np.zeros_like(region), region, np.ones_like(region)])
        return masks, np.array([0.1, 0.9, 0.5], np.float32), None


@pytest.fixture
def stub_sam2(monkeypatch):
    """A stand-in ``sam2`` package: build_sam2 records its arguments, the predictor is the stub."""
    import sys
    import types

    built = []
    pkg = types.ModuleType("sam2")
    build = types.ModuleType("sam2.build_sam")
    build.build_sam2 = lambda config, checkpoint, device=None: (
        built.append((config, checkpoint, device)) or "model"
    )
    pred = types.ModuleType("sam2.sam2_image_predictor")
    pred.SAM2ImagePredictor = _StubPredictor
    for name, module in (
        ("sam2", pkg),
        ("sam2.build_sam", build),
        ("sam2.sam2_image_predictor", pred),
    ):
        monkeypatch.setitem(sys.modules, name, module)
    _StubPredictor.calls = []
    return built


def test_sam2_backend_with_a_stub_predictor(stub_sam2, tmp_path):
    ckpt = tmp_path / "sam2.pt"
    ckpt.write_bytes(b"weights")
    cfg = RefineConfig(backend="sam2", sam2_checkpoint=str(ckpt), sam2_config="cfg.yaml")
    assert sam2_available(cfg)
    seg = build_segmenter(cfg)
    assert isinstance(seg, Sam2Segmenter) and isinstance(seg, PromptSegmenter)
    assert stub_sam2 == [("cfg.yaml", str(ckpt), "cpu")]
    img, gt = _two_blobs_image()
    seg.set_image(img)
    # the point goes over in pixels, as a positive prompt, asking for three candidates; the
    # highest-scoring one comes back
    red = seg.query_point((20.5, 15.5))
    coords, labels, multi = _StubPredictor.calls[-1]
    assert coords.dtype == np.float32 and coords.tolist() == [[20.5, 15.5]]
    assert labels.tolist() == [1] and multi is True
    assert red.dtype == bool and np.array_equal(red, gt & (np.arange(90) < 40)[None, :])
    # Algorithm 1 through it: a coarse mask on 40% of the red object (beta = 0.3) grows to all of
    # it, the blue object (not in the coarse mask) stays out
    coarse = np.zeros((1, 60, 90), bool)
    coarse[0, 10:30, 10:20] = True
    out = refine_masks(img[None], coarse, seg, RefineConfig(backend="sam2"))
    assert np.array_equal(out[0], red)
