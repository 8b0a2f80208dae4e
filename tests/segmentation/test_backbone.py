import numpy as np
import pytest
import skimage.data
import torch
import torch.nn.functional as F

from segmentation.backbone import (
    Backbone,
    BackboneConfig,
    EfficientNetLite0,
    build_backbone,
    load_lite0,
    register_backbone,
    semantic_maps,
)


@pytest.fixture(scope="module")
def lite0():
    return load_lite0(out_strides=(4, 8, 16))


def _to_tensor(img: np.ndarray, size: int = 224) -> torch.Tensor:
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
    return F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def test_imagenet_weights_are_real(lite0):
    # a photo of a cat lands in ImageNet's domestic-cat classes 281-285; a cup of coffee in 967
    # (espresso)
    cat = lite0.classify(_to_tensor(skimage.data.chelsea())).softmax(-1)[0]
    assert 281 <= int(cat.argmax()) <= 285
    assert float(cat[281:286].sum()) > 0.5
    coffee = lite0.classify(_to_tensor(skimage.data.coffee()))[0]
    assert int(coffee.argmax()) in (967, 968, 504)  # espresso, cup, coffee mug


def test_random_weights_do_not_classify_the_cat():
    torch.manual_seed(0)
    model = EfficientNetLite0().eval()
    with torch.no_grad():
        cat = model.classify(_to_tensor(skimage.data.chelsea())).softmax(-1)[0]
    assert float(cat[281:286].sum()) < 0.5


def test_feature_map_shapes(lite0):
    x = torch.rand(2, 3, 64, 96)
    maps = lite0(x)
    assert lite0.strides == (4, 8, 16)
    assert lite0.channels == (24, 40, 112)
    for m, c, s in zip(maps, lite0.channels, lite0.strides):
        assert m.shape == (2, c, 64 // s, 96 // s)


def test_semantic_maps_from_uint8_frames(lite0):
    frames = torch.from_numpy(
        np.random.default_rng(0).integers(0, 255, (3, 50, 70, 3), dtype=np.uint8)
    )
    maps = semantic_maps(lite0, frames, stride=8, batch=2)
    assert maps.shape == (3, sum(lite0.channels), 7, 9)
    # each scale is unit length per pixel
    norms = maps[:, : lite0.channels[0]].norm(dim=1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4)


def test_bad_input_and_registry(lite0, tmp_path):
    with pytest.raises(ValueError, match="B, 3, H, W"):
        lite0(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="out_strides"):
        EfficientNetLite0(out_strides=(3,))
    with pytest.raises(FileNotFoundError, match="backbone.weights"):
        load_lite0(tmp_path / "none.pth")
    with pytest.raises(ValueError, match="unknown backbone"):
        build_backbone(BackboneConfig(name="nope"))

    class Tiny(Backbone):
        channels, strides = (5,), (4,)

        def forward(self, images):
            return [F.avg_pool2d(images, 4).repeat(1, 2, 1, 1)[:, :5]]

    register_backbone("tiny", lambda cfg: Tiny())
    tiny = build_backbone(BackboneConfig(name="tiny"))
    assert semantic_maps(tiny, torch.rand(1, 3, 16, 16), stride=4).shape == (1, 5, 4, 4)
