"""Torch modules back from exported ONNX files: warm starts from a shipped model.

The TorchScript exporter folds every eval-mode BatchNorm into the convolution before it, so
the ONNX file holds (W', b') = (W * g / sqrt(v + eps), beta - m * g / sqrt(v + eps)) per
conv. Loading (W', b') into the conv and an identity-plus-bias BatchNorm (gamma 1, beta b',
mean 0, var 1 - eps) reproduces the exported function exactly in eval mode. Fine-tuning such
a net must keep its batch norms in eval mode (batch statistics would replace the folded
ones); `export.train.real` does.

The convs are matched to the ONNX Conv nodes in graph order (the trace order: stem, blocks,
head conv, score32, score16, score8) and every shape is checked; a mismatch raises
ValueError naming the layer. CRF parameters are constant-folded into many nodes and are not
recovered: a segmenter comes back with T=0 (the FCN alone).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn


def _constants(model) -> dict[str, np.ndarray]:
    from onnx import numpy_helper

    values = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(attr.t)
    return values


def onnx_conv_params(path: str | Path) -> tuple[list[tuple[np.ndarray, np.ndarray | None]], list[np.ndarray]]:
    """([(weight, bias or None)] of every Conv in graph order, [weight] of every Gemm/MatMul)."""
    import onnx

    model = onnx.load(str(path))
    values = _constants(model)
    convs, dense = [], []
    for node in model.graph.node:
        if node.op_type == "Conv":
            w = values.get(node.input[1])
            if w is None:
                raise ValueError(f"{path}: Conv {node.name} weight {node.input[1]} is not a constant")
            b = values.get(node.input[2]) if len(node.input) > 2 and node.input[2] else None
            convs.append((w, b))
        elif node.op_type in ("Gemm", "MatMul"):
            w = values.get(node.input[1])
            b = values.get(node.input[2]) if node.op_type == "Gemm" and len(node.input) > 2 else None
            if w is not None:
                transposed = node.op_type == "Gemm" and any(a.name == "transB" and a.i == 1 for a in node.attribute)
                dense.append((w if transposed else w.T, b))
    return convs, dense


def conv_bn_pairs(backbone: nn.Module) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
    """(conv, its batch norm) of an EfficientNetLite0 in forward order."""
    pairs = [(backbone._conv_stem, backbone._bn0)]
    for block in backbone._blocks:
        if block.has_expand:
            pairs.append((block._expand_conv, block._bn0))
        pairs += [(block._depthwise_conv, block._bn1), (block._project_conv, block._bn2)]
    pairs.append((backbone._conv_head, backbone._bn1))
    return pairs


def _load_folded(conv: nn.Conv2d, bn: nn.BatchNorm2d, weight: np.ndarray, bias: np.ndarray | None, name: str) -> None:
    if tuple(weight.shape) != tuple(conv.weight.shape):
        raise ValueError(f"{name}: ONNX weight {weight.shape} does not fit {tuple(conv.weight.shape)}")
    with torch.no_grad():
        conv.weight.copy_(torch.from_numpy(np.array(weight, np.float32)))
        bn.weight.fill_(1.0)
        bn.bias.copy_(torch.from_numpy(np.array(bias, np.float32)) if bias is not None else torch.zeros_like(bn.bias))
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)


def _load_plain(layer: nn.Module, weight: np.ndarray, bias: np.ndarray | None, name: str) -> None:
    if tuple(weight.shape) != tuple(layer.weight.shape):
        raise ValueError(f"{name}: ONNX weight {weight.shape} does not fit {tuple(layer.weight.shape)}")
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(np.array(weight, np.float32)))
        if layer.bias is not None:
            layer.bias.copy_(torch.from_numpy(np.array(bias, np.float32)) if bias is not None else torch.zeros_like(layer.bias))


def _load_backbone(backbone: nn.Module, convs: list, path: Path) -> list:
    pairs = conv_bn_pairs(backbone)
    if len(convs) < len(pairs):
        raise ValueError(f"{path}: {len(convs)} Conv nodes, the backbone needs {len(pairs)}")
    for k, ((conv, bn), (w, b)) in enumerate(zip(pairs, convs)):
        _load_folded(conv, bn, w, b, f"{path.name} backbone conv {k}")
    return convs[len(pairs):]


def segmenter_from_onnx(path: str | Path, arch: str = "effnet_lite0_fcn8s"):
    """An FCN (T=0) Segmenter with the FCN weights of an exported fcn.onnx / segmenter.onnx."""
    from matmap.export.models import build_segmenter

    path = Path(path)
    model = build_segmenter(arch, num_classes=23, backbone_weights=None, crf_iterations=0)
    convs, _ = onnx_conv_params(path)
    rest = _load_backbone(model.backbone, convs, path)
    scores = [layer for layer in (model.head.score32, model.head.score16, model.head.score8) if layer is not None]
    if len(rest) < len(scores):
        raise ValueError(f"{path}: {len(rest)} score convs after the backbone, {arch} needs {len(scores)}")
    for layer, (w, b), name in zip(scores, rest, ("score32", "score16", "score8")):
        _load_plain(layer, w, b, f"{path.name} head {name}")
    return model.eval()


def classifier_from_onnx(path: str | Path):
    """A Classifier with the weights of an exported classifier.onnx."""
    from matmap.export.models import build_classifier

    path = Path(path)
    model = build_classifier(num_classes=23, pretrained=False)
    convs, dense = onnx_conv_params(path)
    rest = _load_backbone(model.backbone, convs, path)
    if rest or len(dense) != 1:
        raise ValueError(f"{path}: expected the backbone convs and one dense layer, got {len(rest)} extra convs "
                         f"and {len(dense)} dense layers")
    w, b = dense[0]
    _load_plain(model.fc, w, b, f"{path.name} fc")
    return model.eval()
