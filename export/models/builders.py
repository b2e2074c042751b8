"""The network builders (build_classifier, build_segmenter); matmap.export.models re-exports
them. A module of their own so checkpoint.py can use them without importing its package."""
from __future__ import annotations

import os
from pathlib import Path

from matmap.export.models.crf_rnn import CrfRnn, manual_softmax
from matmap.export.models.efficientnet_lite import EfficientNetLite0, load_imagenet_state_dict
from matmap.export.models.segmenter import ARCHS, Classifier, Segmenter, parse_arch
from matmap.export.models.vgg import VGG16Backbone

DEFAULT_ARCH = "effnet_lite0_fcn8s"
DEFAULT_NUM_CLASSES = 23
VGG16_WEIGHTS_ENV = "MATMAP_VGG16_WEIGHTS"  # optional path of a torchvision vgg16 .pth


def build_classifier(*, num_classes: int = DEFAULT_NUM_CLASSES, pretrained: bool = True) -> Classifier:
    """EfficientNet-Lite0 classifier. pretrained: ImageNet backbone (and the ImageNet head when
    num_classes == 1000); otherwise random init. forward -> logits [N, num_classes]."""
    if num_classes < 2:
        raise ValueError(f"num_classes must be >= 2, got {num_classes}")
    backbone = EfficientNetLite0()
    model = Classifier(num_classes, backbone)
    if pretrained:
        state = load_imagenet_state_dict()
        backbone.load_state_dict(state, strict=True)
        if num_classes == 1000:
            model.fc.load_state_dict({"weight": state["_fc.weight"], "bias": state["_fc.bias"]})
    return model


def build_segmenter(arch: str = DEFAULT_ARCH, *, num_classes: int = DEFAULT_NUM_CLASSES,
                    crf_iterations: int = 5, backbone_weights: str | Path | None = "imagenet",
                    **crf_options) -> Segmenter:
    """FCN-32s/16s/8s on EfficientNet-Lite0 or VGG-16 + CRF-RNN with `crf_iterations` steps.

    backbone_weights: "imagenet" (Lite0: the shipped ImageNet weights; VGG-16: the torchvision
    .pth named by $MATMAP_VGG16_WEIGHTS, else an error: nothing is downloaded), None (random),
    or a path (Lite0: a lukemelas-format state dict; VGG-16: a torchvision vgg16 state dict).
    crf_options: keyword arguments of CrfRnn (grid_stride, window, theta_alpha, ...).
    """
    backbone_name, _ = parse_arch(arch)
    if num_classes < 2:
        raise ValueError(f"num_classes must be >= 2, got {num_classes}")
    if backbone_name == "effnet_lite0":
        backbone = EfficientNetLite0()
        if backbone_weights == "imagenet":
            backbone.load_state_dict(load_imagenet_state_dict(), strict=True)
        elif backbone_weights is not None:
            _load_effnet(backbone, Path(backbone_weights))
    else:
        backbone = VGG16Backbone()
        if backbone_weights == "imagenet":
            env = os.environ.get(VGG16_WEIGHTS_ENV)
            if not env:
                raise FileNotFoundError(
                    "backbone_weights='imagenet' for VGG-16 needs a torchvision vgg16 .pth: pass its path "
                    f"as backbone_weights or set ${VGG16_WEIGHTS_ENV} (nothing is downloaded); None = random")
            backbone.load_torchvision(env)
        elif backbone_weights is not None:
            backbone.load_torchvision(backbone_weights)
    crf = CrfRnn(num_classes, crf_iterations, **crf_options)
    return Segmenter(arch, num_classes, backbone, crf)


def _load_effnet(backbone: EfficientNetLite0, path: Path) -> None:
    import torch

    if not path.is_file():
        raise FileNotFoundError(f"backbone_weights: no EfficientNet-Lite0 state dict at {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    missing, unexpected = backbone.load_state_dict(state, strict=False)
    if [k for k in missing if not k.startswith("_fc.")] or unexpected:
        raise ValueError(f"backbone_weights: {path} is not an EfficientNet-Lite0 state dict "
                         f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
