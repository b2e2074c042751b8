"""A tiny segmenter that follows the ONNX model contract (docs/interfaces.md), built with
onnx.helper so service tests never wait for the real model.

Each pixel gets the class whose palette colour is nearest (a Gaussian score
logit_c = x.p_c / s^2 - |p_c|^2 / (2 s^2), x and p in [0, 1]); `segmenter.onnx` uses s = 0.1
(sharp, stands in for FCN+CRF), `fcn.onnx` s = 0.3 (softer probabilities, same argmax), so a
test can tell which file ran. Softmax is Exp(x - ReduceMax) / ReduceSum (FACTS.md).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from matmap.mapper.classes import MINC_CLASSES, MINC_PALETTE


def build_segmenter(path: Path, sigma: float, crf_iterations: int, extra_metadata: dict | None = None) -> Path:
    palette = np.asarray(MINC_PALETTE, np.float32) / 255.0          # [C, 3]
    weight = (palette / sigma**2).reshape(len(palette), 3, 1, 1).astype(np.float32)
    bias = (-(palette**2).sum(axis=1) / (2 * sigma**2)).astype(np.float32)
    nodes = [
        helper.make_node("Cast", ["image"], ["image_f"], to=TensorProto.FLOAT),
        helper.make_node("Transpose", ["image_f"], ["nchw"], perm=[0, 3, 1, 2]),
        helper.make_node("Mul", ["nchw", "inv255"], ["x"]),
        helper.make_node("Conv", ["x", "W", "B"], ["logits"]),
        helper.make_node("ReduceMax", ["logits", "axis1"], ["lmax"], keepdims=1),
        helper.make_node("Sub", ["logits", "lmax"], ["shifted"]),
        helper.make_node("Exp", ["shifted"], ["e"]),
        helper.make_node("ReduceSum", ["e", "axis1"], ["esum"], keepdims=1),
        helper.make_node("Div", ["e", "esum"], ["probs"]),
        helper.make_node("ArgMax", ["logits"], ["argmax"], axis=1, keepdims=0),
        helper.make_node("Cast", ["argmax"], ["labels"], to=TensorProto.UINT8),
    ]
    inits = [numpy_helper.from_array(weight, "W"), numpy_helper.from_array(bias, "B"),
             numpy_helper.from_array(np.array(1 / 255.0, np.float32), "inv255"),
             numpy_helper.from_array(np.array([1], np.int64), "axis1")]
    graph = helper.make_graph(
        nodes, "tiny_segmenter",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, ["N", "H", "W", 3])],
        [helper.make_tensor_value_info("labels", TensorProto.UINT8, ["N", "H", "W"]),
         helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", len(palette), "H", "W"])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    for key, value in {"classes": json.dumps(list(MINC_CLASSES)), "palette": json.dumps([list(p) for p in MINC_PALETTE]),
                       "crf_iterations": str(crf_iterations), "arch": f"tiny-nearest-palette(sigma={sigma})",
                       "training": "none: a test fixture that labels pixels by their nearest palette colour",
                       **(extra_metadata or {})}.items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def build_model_dir(folder: Path, extra_metadata: dict | None = None) -> Path:
    """segmenter.onnx + fcn.onnx; `extra_metadata` adds metadata_props (e.g. known_classes)."""
    folder.mkdir(parents=True, exist_ok=True)
    build_segmenter(folder / "segmenter.onnx", sigma=0.1, crf_iterations=5, extra_metadata=extra_metadata)
    build_segmenter(folder / "fcn.onnx", sigma=0.3, crf_iterations=0, extra_metadata=extra_metadata)
    return folder


def palette_image(class_index: int, height: int, width: int) -> np.ndarray:
    """An RGB uint8 [H, W, 3] image filled with the class's palette colour."""
    return np.broadcast_to(np.asarray(MINC_PALETTE[class_index], np.uint8), (height, width, 3)).copy()
