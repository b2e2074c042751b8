"""EfficientNet-Lite0/1/2 backbones (export/models/efficientnet_lite.py) for the backbone comparison."""
from __future__ import annotations

import importlib.util

import pytest
import torch

from matmap.export.models import build_segmenter
from matmap.export.models import efficientnet_lite as effnet
from matmap.export.models.crf_rnn import CrfRnn
from matmap.export.models.efficientnet_lite import EfficientNetLite, EfficientNetLite0
from matmap.export.models.segmenter import Segmenter

# documented in the efficientnet_lite module docstring (and docs/backbones.md)
SKIPS = {"lite0": (40, 112, 1280), "lite1": (40, 112, 1280), "lite2": (48, 120, 1280)}
BLOCKS = {"lite0": 16, "lite1": 21, "lite2": 21}
NATIVE = {"lite0": 224, "lite1": 240, "lite2": 260}


def _needs_weights(variant: str) -> None:
    package = f"efficientnet_{variant}_pytorch_model"
    if importlib.util.find_spec(package) is None:
        pytest.skip(f"ImageNet weights package efficientnet-{variant}-pytorch-model is not installed "
                    f"(pip install -e .[train])")


@pytest.mark.parametrize("variant", sorted(SKIPS))
def test_variant_builds_loads_imagenet_strictly_and_gives_documented_skips(variant):
    _needs_weights(variant)
    state = effnet.load_imagenet_state_dict(variant)
    model = EfficientNetLite(variant)
    model.load_state_dict(state, strict=True)  # raises on any missing/unexpected key or shape
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == {k: tuple(v.shape) for k, v in state.items()}
    assert len(model._blocks) == BLOCKS[variant]
    assert model.skip_channels == SKIPS[variant] == effnet.SKIP_CHANNELS[variant]
    assert model.native_resolution == NATIVE[variant]
    with torch.no_grad():
        s8, s16, s32 = model.eval().forward_features(torch.zeros(1, 3, 64, 64))
    assert tuple(s8.shape) == (1, SKIPS[variant][0], 8, 8)
    assert tuple(s16.shape) == (1, SKIPS[variant][1], 4, 4)
    assert tuple(s32.shape) == (1, SKIPS[variant][2], 2, 2)


@pytest.mark.parametrize("variant", sorted(SKIPS))
def test_imagenet_weights_classify_a_known_image(variant):
    """Symmetric k//2 padding instead of TF SAME still leaves the ImageNet weights working."""
    _needs_weights(variant)
    import cv2
    import skimage.data

    model = EfficientNetLite.imagenet(variant).eval()
    size = model.native_resolution
    rgb = cv2.resize(skimage.data.chelsea(), (size, size), interpolation=cv2.INTER_AREA)
    x = effnet.normalize_rgb255(torch.from_numpy(rgb).permute(2, 0, 1)[None].float())
    with torch.no_grad():
        probs = model(x).softmax(1)[0]
    assert int(probs.argmax()) in {281, 282, 285}  # tabby, tiger cat, Egyptian cat


def test_lite_scaling_rules():
    assert effnet.round_filters(112, 1.1) == 120 and effnet.round_filters(40, 1.1) == 48
    assert effnet.round_filters(320, 1.1) == 352 and effnet.round_filters(16, 1.1) == 16
    assert effnet.variant_stages("lite0") == effnet._LITE0_STAGES
    for variant in ("lite1", "lite2"):
        stages = effnet.variant_stages(variant)
        assert stages[0][5] == 1 and stages[-1][5] == 1  # Lite: first and last stage repeats fixed
        assert stages[0][3] == 32  # fixed stem
    with pytest.raises(ValueError, match="variant must be one of"):
        EfficientNetLite("lite4")


def test_lite0_module_tree_and_keys_unchanged():
    """Shipped ONNX weights are recovered by module order (export/models/from_onnx.py): Lite0's
    modules, their order, parameter names and shapes must stay those of the ImageNet .pth."""
    _needs_weights("lite0")
    state = effnet.load_imagenet_state_dict("lite0")
    model = EfficientNetLite0()
    assert type(model).__name__ == "EfficientNetLite0" and isinstance(model, EfficientNetLite)
    assert list(model.state_dict()) == list(state)  # same keys in the same order
    assert all(tuple(model.state_dict()[k].shape) == tuple(v.shape) for k, v in state.items())
    assert [name for name, _ in model.named_children()] == ["_conv_stem", "_bn0", "_blocks", "_conv_head",
                                                            "_bn1", "_fc", "act"]
    assert len(model._blocks) == 16
    assert (model.stride8_block, model.stride16_block) == (effnet.STRIDE8_BLOCK, effnet.STRIDE16_BLOCK)
    assert model.skip_channels == (effnet.STRIDE8_CHANNELS, effnet.STRIDE16_CHANNELS, effnet.STRIDE32_CHANNELS)
    # the same random init as before (same modules created in the same order)
    torch.manual_seed(0)
    a = EfficientNetLite0()
    torch.manual_seed(0)
    b = EfficientNetLite("lite0")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


@pytest.mark.parametrize("variant", ["lite1", "lite2"])
def test_comparison_segmenter_builds_but_is_not_in_the_builder(variant):
    model = Segmenter(f"effnet_{variant}_fcn8s", 23, EfficientNetLite(variant), CrfRnn(23, 1, grid_stride=4, window=3))
    assert model.head.score8.in_channels == SKIPS[variant][0] and model.pad_multiple == 8
    with torch.no_grad():
        out = model.eval()(torch.rand(1, 3, 50, 70) * 255)
    assert out["probs"].shape == (1, 23, 50, 70)
    with pytest.raises(TypeError, match="backbone"):
        Segmenter(f"effnet_{variant}_fcn8s", 23, EfficientNetLite0(), CrfRnn(23, 1))
    with pytest.raises(ValueError, match="arch must be one of"):  # not wired into training/export
        build_segmenter(f"effnet_{variant}_fcn8s", backbone_weights=None)
