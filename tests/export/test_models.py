"""Backbones, FCN heads and the builder API (export.models)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data
import torch

from matmap.export.models import ARCHS, build_classifier, build_segmenter, load_checkpoint, save_checkpoint
from matmap.export.models.vgg import VGG16Backbone

CAT_CLASSES = {281, 282, 285}          # ImageNet: tabby, tiger cat, Egyptian cat
COFFEE_CLASSES = {504, 967, 968}       # coffee mug, espresso, cup


def _as_batch(rgb: np.ndarray, size: int = 224) -> torch.Tensor:
    small = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(small).permute(2, 0, 1)[None].float()


@pytest.fixture(scope="module")
def imagenet_classifier():
    return build_classifier(num_classes=1000, pretrained=True).eval()


@pytest.mark.parametrize("image, expected", [("chelsea", CAT_CLASSES), ("coffee", COFFEE_CLASSES)])
def test_imagenet_weights_classify_known_images(imagenet_classifier, image, expected):
    with torch.no_grad():
        probs = imagenet_classifier(_as_batch(getattr(skimage.data, image)())).softmax(1)[0]
    top5 = probs.topk(5).indices.tolist()
    assert top5[0] in expected, f"{image}: top-5 {top5}"
    assert probs[list(expected)].sum() > 0.5


def test_random_classifier_does_not_know_cats():
    torch.manual_seed(0)
    model = build_classifier(num_classes=1000, pretrained=False).eval()
    with torch.no_grad():
        probs = model(_as_batch(skimage.data.chelsea())).softmax(1)[0]
    assert probs[list(CAT_CLASSES)].sum() < 0.05


def test_classifier_shapes_and_head_size():
    model = build_classifier().eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 96, 128) * 255)
    assert out.shape == (2, 23) and out.dtype == torch.float32
    with pytest.raises(ValueError, match="image"):
        model(torch.rand(1, 1, 64, 64))


@pytest.mark.parametrize("arch", [a for a in ARCHS if a.startswith("effnet")])
def test_effnet_segmenter_outputs(arch):
    model = build_segmenter(arch, crf_iterations=2).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 75, 101) * 255)
    assert set(out) == {"logits", "scores", "probs"}
    for value in out.values():
        assert value.shape == (2, 23, 75, 101) and value.dtype == torch.float32
    assert torch.allclose(out["probs"].sum(1), torch.ones(2, 75, 101), atol=1e-5)
    assert torch.allclose(out["scores"].softmax(1), out["probs"], atol=1e-5)
    assert not torch.allclose(out["scores"], out["logits"])


def test_vgg_segmenter_outputs():
    model = build_segmenter("vgg16_fcn8s", crf_iterations=1, backbone_weights=None).eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 80) * 255)
    assert out["probs"].shape == (1, 23, 64, 80)


def test_crf_iterations_zero_means_fcn_only():
    model = build_segmenter(crf_iterations=5).eval()
    x = torch.rand(1, 3, 64, 64) * 255
    model.set_crf_iterations(0)
    assert model.crf_iterations == 0
    with torch.no_grad():
        out = model(x)
    assert torch.equal(out["scores"], out["logits"])
    with pytest.raises(ValueError, match="iterations"):
        model.set_crf_iterations(-1)


def test_bad_arch_and_bad_weights_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="arch must be one of"):
        build_segmenter("resnet_fcn8s")
    with pytest.raises(FileNotFoundError, match="backbone_weights"):
        build_segmenter("vgg16_fcn8s", backbone_weights=tmp_path / "missing.pth")
    with pytest.raises(FileNotFoundError, match="MATMAP_VGG16_WEIGHTS"):
        build_segmenter("vgg16_fcn32s", backbone_weights="imagenet")


def test_staged_init_fcn32_to_16_to_8():
    torch.manual_seed(0)
    fcn32 = build_segmenter("effnet_lite0_fcn32s", crf_iterations=0)
    torch.nn.init.normal_(fcn32.head.score32.weight, std=0.05)
    fcn16 = build_segmenter("effnet_lite0_fcn16s", crf_iterations=0, backbone_weights=None)
    fcn16.init_from(fcn32)
    fcn8 = build_segmenter("effnet_lite0_fcn8s", crf_iterations=0, backbone_weights=None)
    fcn8.init_from(fcn16)
    assert torch.equal(fcn8.head.score32.weight, fcn32.head.score32.weight)
    assert torch.equal(fcn8.backbone._conv_stem.weight, fcn32.backbone._conv_stem.weight)
    assert fcn8.head.score8.weight.abs().sum() == 0  # new skip starts at zero
    x = torch.rand(1, 3, 128, 128) * 255
    with torch.no_grad():
        a = fcn32.eval()(x)["probs"].argmax(1)
        b = fcn8.eval()(x)["probs"].argmax(1)
    assert (a == b).float().mean() > 0.9  # equal up to bilinear resampling 32 -> 16 -> 8
    with pytest.raises(ValueError, match="finer"):
        fcn32.init_from(fcn8)
    with pytest.raises(TypeError):
        fcn8.init_from(build_segmenter("vgg16_fcn32s", backbone_weights=None))


def test_load_backbone_from_classifier():
    classifier = build_classifier(pretrained=False)
    segmenter = build_segmenter(backbone_weights=None)
    segmenter.load_backbone_from_classifier(classifier)
    assert torch.equal(segmenter.backbone._blocks[7]._project_conv.weight,
                       classifier.backbone._blocks[7]._project_conv.weight)


def test_vgg_torchvision_state_round_trip():
    torch.manual_seed(0)
    a, b = VGG16Backbone(), VGG16Backbone()
    b.load_torchvision_state(a.torchvision_state())
    assert torch.equal(a.fc6.weight, b.fc6.weight) and torch.equal(a.features[28].weight, b.features[28].weight)
    with pytest.raises(ValueError, match="not a torchvision VGG-16"):
        b.load_torchvision_state({"features.0.weight": torch.zeros(64, 3, 3, 3)})


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    segmenter = build_segmenter(crf_iterations=3, backbone_weights=None, window=3).eval()
    torch.nn.init.normal_(segmenter.head.score8.weight, std=0.1)
    with torch.no_grad():
        segmenter.crf.log_theta_beta.fill_(2.0)
    path = save_checkpoint(tmp_path / "c.pt", segmenter=segmenter, training="unit test")
    loaded = load_checkpoint(path)
    assert loaded.training == "unit test" and loaded.classifier is None
    assert loaded.segmenter.config() == segmenter.config()
    x = torch.rand(1, 3, 64, 64) * 255
    with torch.no_grad():
        assert torch.equal(loaded.segmenter.eval()(x)["probs"], segmenter(x)["probs"])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception):
        load_checkpoint(tmp_path / "junk.pt")



def test_upsampling_keeps_cells_in_place_at_unaligned_sizes():
    """A hot grid cell i (stride 8) lands on pixels 8i..8i+7 at any output size: the upsampling
    factor is exactly the stride and the result is cropped (no stretching to the size)."""
    from matmap.export.models.crf_rnn import upsample_probs
    from matmap.export.models.segmenter import _upsample2_to

    grid = torch.zeros(1, 2, 5, 6)
    grid[0, 1, 2, 3] = 8.0
    probs = upsample_probs(grid, (37, 45), stride=8)[0, 1]
    assert probs.shape == (37, 45)
    rows, cols = probs.max(1).values, probs.max(0).values
    assert set(torch.nonzero(rows == rows.max()).flatten().tolist()) <= set(range(16, 24))
    assert set(torch.nonzero(cols == cols.max()).flatten().tolist()) <= set(range(24, 32))
    full = upsample_probs(grid, (40, 48), stride=8)[0, 1]  # the padded size: the same pixels
    assert torch.equal(probs, full[:37, :45])
    coarse = torch.randn(1, 3, 4, 5)
    like = torch.zeros(1, 1, 7, 10)  # ceil(finer) cells
    up = _upsample2_to(coarse, like)
    assert up.shape[-2:] == (7, 10)
    assert torch.equal(up, torch.nn.functional.interpolate(coarse, size=(8, 10), mode="bilinear",
                                                           align_corners=False)[..., :7, :])


def test_pad_multiples():
    """Lite0 (ceil(H/s) maps at every stride) pads to 8, VGG (floor max-pools) to 32; outputs keep the input size."""
    from matmap.export.models.segmenter import pad_input

    lite0 = build_segmenter(crf_iterations=1, backbone_weights=None).eval()
    vgg = build_segmenter("vgg16_fcn8s", crf_iterations=0, backbone_weights=None).eval()
    assert (lite0.pad_multiple, vgg.pad_multiple) == (8, 32)
    coarse_grid = build_segmenter(crf_iterations=1, grid_stride=16, backbone_weights=None)
    assert coarse_grid.pad_multiple == 16  # whole CRF cells
    x = torch.rand(1, 3, 70, 93) * 255
    assert pad_input(x, 8).shape[-2:] == (72, 96) and pad_input(x, 1) is x
    with torch.no_grad():
        for model in (lite0, vgg):
            assert model.forward_probs(x).shape == (1, 23, 70, 93)
