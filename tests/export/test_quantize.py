"""int8 static quantization: loads, keeps the contract, agrees with fp32 on real images."""
from __future__ import annotations

import cv2
import numpy as np
import onnx
import pytest
import torch

from matmap.export.crf_reference import smdra_samples
from matmap.export.models import build_segmenter
from matmap.export.models.probe import fit_score_layers
from matmap.export.onnx_export import contract_metadata, export_segmenter, read_metadata
from matmap.export.quantize import calibration_images, quantize_model, ort_session


@pytest.fixture(scope="module")
def fp32_and_int8(shared_data, tmp_path_factory):
    """Default segmenter (T=5) whose score layers are fitted on SMDRA photos (a linear probe, so
    predictions are real and confident), exported, and quantized on other SMDRA photos."""
    samples = list(smdra_samples(shared_data / "smdra", 40))
    train = samples[0:40:5]
    torch.manual_seed(0)
    model = build_segmenter(crf_iterations=5)
    size = (192, 192)
    fit_score_layers(model, [cv2.resize(i, size, interpolation=cv2.INTER_AREA) for i, _, _ in train],
                     [cv2.resize(l, size, interpolation=cv2.INTER_NEAREST) for _, l, _ in train], steps=100)
    folder = tmp_path_factory.mktemp("int8")
    fp32 = export_segmenter(model, folder / "segmenter.onnx",
                            metadata=contract_metadata(arch=model.arch, crf_iterations=5, training="probe"))
    calib = [cv2.resize(i, (320, 320), interpolation=cv2.INTER_AREA) for i, _, _ in samples[1:40:6]]
    int8 = quantize_model(fp32, folder / "segmenter.int8.onnx", calib)
    used = {name for _, _, name in train + samples[1:40:6]}
    held_out = [s for s in samples if s[2] not in used]
    return fp32, int8, held_out


@pytest.mark.shared_data
def test_int8_model_is_qdq_and_keeps_contract(fp32_and_int8):
    fp32, int8, _ = fp32_and_int8
    graph = onnx.load(str(int8)).graph
    ops = {n.op_type for n in graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    # per-channel weights: some DequantizeLinear has a vector scale
    inits = {i.name: i for i in graph.initializer}
    assert any(len(inits[n.input[1]].dims) == 1 and inits[n.input[1]].dims[0] > 1
               for n in graph.node if n.op_type == "DequantizeLinear" and n.input[1] in inits)
    meta = read_metadata(int8)
    assert meta["crf_iterations"] == "5" and "int8" in meta["quantization"]
    session = ort_session(int8)
    labels, probs = session.run(None, {"image": np.zeros((1, 100, 140, 3), np.uint8)})
    assert labels.shape == (1, 100, 140) and labels.dtype == np.uint8 and probs.shape == (1, 23, 100, 140)


@pytest.mark.shared_data
def test_int8_agrees_with_fp32_on_real_images(fp32_and_int8):
    fp32, int8, held_out = fp32_and_int8
    a, b = ort_session(fp32), ort_session(int8)
    for image, truth, name in held_out[:3]:
        la = a.run(None, {"image": image[None]})[0][0]
        lb = b.run(None, {"image": image[None]})[0][0]
        assert (la == lb).mean() >= 0.98, name
        assert abs((la == truth).mean() - (lb == truth).mean()) <= 0.01, name


def test_calibration_images_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="calib_dir"):
        calibration_images(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no images"):
        calibration_images(tmp_path)
    cv2.imwrite(str(tmp_path / "a.png"), np.full((40, 50, 3), 90, np.uint8))
    (images,) = [calibration_images(tmp_path, size=(32, 48))]
    assert len(images) == 1 and images[0].shape == (32, 48, 3) and images[0].dtype == np.uint8
    with pytest.raises(ValueError, match="calibration"):
        quantize_model(tmp_path / "x.onnx", tmp_path / "y.onnx", images, calibration="bogus")
