"""ONNX export: the model contract, dynamic sizes, checker, torch-vs-ORT parity, metadata."""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from export.models import build_classifier, build_segmenter
from export.onnx_export import (OPSET, SegmenterContract, contract_metadata, export_all, export_classifier,
                                export_segmenter, read_metadata)
from export.quantize import ort_session
from mapper.classes import MINC_CLASSES, MINC_PALETTE

SIZES = [(96, 128), (150, 113)]  # two sizes, one not a multiple of the strides


def _export(tmp_path_factory, crf_iterations, skip_std):
    torch.manual_seed(0)
    model = build_segmenter(crf_iterations=crf_iterations).eval()
    if skip_std:  # non-zero skip layers (they start at zero)
        torch.nn.init.normal_(model.head.score8.weight, std=skip_std)
        torch.nn.init.normal_(model.head.score16.weight, std=skip_std)
    path = tmp_path_factory.mktemp("onnx") / f"segmenter_t{crf_iterations}.onnx"
    meta = contract_metadata(arch=model.arch, crf_iterations=crf_iterations, training="unit test")
    export_segmenter(model, path, metadata=meta)
    return model, path


@pytest.fixture(scope="module")
def segmenter_and_file(tmp_path_factory):
    """T=5 with the builder's own init (random score32, zero skips). With random skips at std 0.01
    the T=5 parity is ~1.2e-4 at near-tie pixels, where mean-field amplifies fp32 rounding of the
    FCN logits ~20x: torch fp32 vs torch fp64 differs by 7.5e-5 there too (docs/crf.md)."""
    return _export(tmp_path_factory, 5, 0.0)


@pytest.fixture(scope="module")
def fcn_and_file(tmp_path_factory):
    return _export(tmp_path_factory, 0, 0.02)


def test_graph_is_checker_clean_with_opset_17(segmenter_and_file):
    _, path = segmenter_and_file
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= OPSET >= 17
    assert not any(n.domain not in ("", "ai.onnx") for n in model.graph.node)  # standard ops only
    assert "Softmax" not in {n.op_type for n in model.graph.node}  # ORT's NCHW Softmax is slow


def test_contract_signature(segmenter_and_file):
    _, path = segmenter_and_file
    session = ort_session(path)
    (image,) = session.get_inputs()
    assert image.name == "image" and image.type == "tensor(uint8)" and image.shape[3] == 3
    assert all(isinstance(d, str) for d in image.shape[:3])  # N, H, W dynamic
    outputs = {o.name: o for o in session.get_outputs()}
    assert set(outputs) == {"labels", "probs"}
    assert outputs["labels"].type == "tensor(uint8)" and outputs["probs"].type == "tensor(float)"
    assert outputs["probs"].shape[1] == 23


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("which", ["segmenter_and_file", "fcn_and_file"])
def test_ort_matches_torch_at_two_sizes(request, which, size):
    model, path = request.getfixturevalue(which)
    session = ort_session(path)
    rng = np.random.default_rng(sum(size))
    image = rng.integers(0, 256, (2, *size, 3), dtype=np.uint8)
    labels, probs = session.run(None, {"image": image})
    assert labels.shape == (2, *size) and labels.dtype == np.uint8
    assert probs.shape == (2, 23, *size) and probs.dtype == np.float32
    with torch.no_grad():
        ref_labels, ref_probs = SegmenterContract(model)(torch.from_numpy(image))
        direct = model(torch.from_numpy(image).permute(0, 3, 1, 2).float())["probs"]
    assert np.abs(probs - ref_probs.numpy()).max() <= 1e-4
    assert torch.allclose(direct, ref_probs, atol=1e-6)
    assert np.allclose(probs.sum(1), 1.0, atol=1e-4)
    assert (labels == probs.argmax(1)).mean() > 0.999
    assert (labels == ref_labels.numpy()).mean() > 0.999


def test_metadata(segmenter_and_file):
    _, path = segmenter_and_file
    meta = read_metadata(path)
    assert json.loads(meta["classes"]) == list(MINC_CLASSES)
    assert json.loads(meta["palette"]) == [list(c) for c in MINC_PALETTE]
    assert meta["crf_iterations"] == "5" and meta["arch"] == "effnet_lite0_fcn8s"
    assert meta["training"] == "unit test"


def test_metadata_is_validated(tmp_path):
    model = build_segmenter(crf_iterations=1, backbone_weights=None)
    with pytest.raises(ValueError, match="crf_iterations"):
        export_segmenter(model, tmp_path / "x.onnx",
                         metadata=contract_metadata(arch=model.arch, crf_iterations=5, training="x"))
    with pytest.raises(ValueError, match="missing"):
        export_segmenter(model, tmp_path / "x.onnx", metadata={"arch": "x"})


def test_classifier_contract(tmp_path):
    model = build_classifier().eval()
    path = export_classifier(model, tmp_path / "classifier.onnx",
                             metadata=contract_metadata(arch="effnet_lite0_classifier", crf_iterations=0,
                                                        training="unit test"))
    session = ort_session(path)
    for size in [(64, 64), (120, 90)]:
        image = np.random.default_rng(0).integers(0, 256, (3, *size, 3), dtype=np.uint8)
        (probs,) = session.run(None, {"image": image})
        assert probs.shape == (3, 23) and probs.dtype == np.float32
        with torch.no_grad():
            ref = model(torch.from_numpy(image).permute(0, 3, 1, 2).float()).softmax(1).numpy()
        assert np.abs(probs - ref).max() <= 1e-4
    assert read_metadata(path)["crf_iterations"] == "0"


def test_export_all_writes_the_model_directory(tmp_path):
    written = export_all(tmp_path, crf_iterations=2, also_iterations=[3])
    names = sorted(p.name for p in written)
    assert names == ["classifier.onnx", "fcn.onnx", "segmenter.onnx", "segmenter_t3.onnx"]
    assert read_metadata(tmp_path / "fcn.onnx")["crf_iterations"] == "0"
    assert read_metadata(tmp_path / "segmenter.onnx")["crf_iterations"] == "2"
    assert read_metadata(tmp_path / "segmenter.onnx")["training"].startswith("untrained")
    image = np.zeros((1, 64, 96, 3), np.uint8)
    for name in ("segmenter", "fcn"):
        labels, probs = ort_session(tmp_path / f"{name}.onnx").run(None, {"image": image})
        assert labels.shape == (1, 64, 96) and probs.shape == (1, 23, 64, 96)
    with pytest.raises(ValueError, match="calib_dir"):
        export_all(tmp_path, int8=True)
