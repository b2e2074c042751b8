"""ONNX export: the model contract, dynamic sizes, checker, torch-vs-ORT parity, metadata."""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from matmap.export.models import build_classifier, build_segmenter
from matmap.export.onnx_export import (OPSET, SegmenterContract, contract_metadata, export_all, export_classifier,
                                export_segmenter, read_metadata)
from matmap.export.quantize import ort_session
from matmap.mapper.classes import MINC_CLASSES, MINC_PALETTE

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


def _slice_graph(extra_consumer: bool):
    """x [1,2,H,W] -> Slice(axis 2, end = H - 1) -> Slice(axis 3, end 3) -> y (the exporter's crop form)."""
    from onnx import TensorProto, helper, numpy_helper

    const = lambda name, values: helper.make_node(  # noqa: E731
        "Constant", [], [name], value=numpy_helper.from_array(np.array(values, np.int64), name))
    nodes = [const("zero", [0]), const("one", [1]), const("two", [2]), const("three", [3]),
             const("axis2", [2]), const("axis3", [3]),
             helper.make_node("Shape", ["x"], ["shape"]), helper.make_node("Slice", ["shape", "two", "three"], ["h"]),
             helper.make_node("Sub", ["h", "one"], ["h1"]),
             helper.make_node("Slice", ["x", "zero", "h1", "axis2"], ["rows"]),
             helper.make_node("Slice", ["rows", "zero", "three", "axis3"], ["y"])]
    outputs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, "h", 3])]
    if extra_consumer:
        nodes.append(helper.make_node("Identity", ["rows"], ["rows_out"]))
        outputs.append(helper.make_tensor_value_info("rows_out", TensorProto.FLOAT, [1, 2, "h", "W"]))
    graph = helper.make_graph(nodes, "crop", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, "H", "W"])],
                              outputs)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])


def test_merge_chained_slices_gives_one_slice_with_the_same_values():
    import onnxruntime as ort

    from matmap.export.onnx_export import merge_chained_slices

    model = _slice_graph(extra_consumer=False)
    x = np.random.default_rng(0).normal(size=(1, 2, 6, 7)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(  # noqa: E731
        None, {"x": x})[0]
    before = run(model)
    assert merge_chained_slices(model) == 1
    slices = [n for n in model.graph.node if n.op_type == "Slice" and n.input[0] == "x"]
    assert len(slices) == 1 and slices[0].output[0] == "y"
    constants = {n.output[0] for n in model.graph.node if n.op_type == "Constant"}
    assert "axis2" not in constants and "axis3" not in constants and "three" in constants  # only dead ones go
    np.testing.assert_array_equal(run(model), before)
    np.testing.assert_array_equal(before, x[:, :, :5, :3])
    shared = _slice_graph(extra_consumer=True)  # the first Slice's output is used elsewhere: kept
    assert merge_chained_slices(shared) == 0


def test_exported_crop_is_one_slice(segmenter_and_file):
    _, path = segmenter_and_file
    graph = onnx.load(str(path)).graph
    (crop,) = [n for n in graph.node if "probs" in n.output]
    assert crop.op_type == "Slice"
    producer = {out: n for n in graph.node for out in n.output}
    assert producer[crop.input[0]].op_type == "Resize"  # cropped straight from the Resize, in one copy


@pytest.mark.parametrize("arch,grid_stride,window", [("effnet_lite0_fcn8s", 4, 3), ("effnet_lite0_fcn8s", 16, 5),
                                                     ("effnet_lite0_fcn32s", 8, 5)])
def test_symbolic_shape_inference_for_int8_preprocessing(tmp_path, arch, grid_stride, window):
    """quant_pre_process runs ORT's symbolic shape inference without dimension merging; it must
    resolve every tensor of the graph (the crops and the band slices) for other CRF geometries too."""
    from onnxruntime.tools.symbolic_shape_infer import SymbolicShapeInference

    model = build_segmenter(arch, crf_iterations=2, grid_stride=grid_stride, window=window,
                            backbone_weights=None).eval()
    path = export_segmenter(model, tmp_path / "m.onnx",
                            metadata=contract_metadata(arch=arch, crf_iterations=2, training="unit test"))
    inferred = SymbolicShapeInference.infer_shapes(onnx.load(str(path)), auto_merge=False)
    shapes = {v.name: v for v in inferred.graph.value_info}
    assert all(out in shapes for node in inferred.graph.node if node.op_type == "Slice" for out in node.output)


def test_bench_compare_models_runs_files_alternately(segmenter_and_file):
    from matmap.export.bench_model import compare_models

    _, path = segmenter_and_file
    report = compare_models([path, path], size=(64, 96), repeats=2, threads=1)
    assert report["size"] == "64x96" and report["threads"] == 1
    assert [r["repeats"] for r in report["rows"]] == [2, 2]
    assert report["rows"][1]["max_abs_probs_diff_vs_first"] == 0.0
    assert report["rows"][1]["label_diff_fraction_vs_first"] == 0.0
    assert len(report["median_of_paired_ratios_vs_first"]) == 1 and report["rows"][0]["median_ms"] > 0
