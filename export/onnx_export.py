"""ONNX export with the model contract of docs/interfaces.md.

Segmenter graph: `image` uint8 [N,H,W,3] RGB -> `labels` uint8 [N,H,W], `probs` float32
[N,C,H,W]; classifier graph: `image` uint8 [N,H,W,3] -> `probs` float32 [N,C]. N, H, W are
dynamic, opset 17, metadata_props `classes`, `palette`, `crf_iterations`, `arch`, `training`.

Exporter: the TorchScript exporter (`dynamo=False`). It exports the unrolled CRF with dynamic
H/W in a few seconds, checker-clean, and tests/export/test_onnx_export.py checks ORT against
torch at two sizes. The dynamo exporter of torch 2.13 (`dynamo=True` with `dynamic_shapes`
N/H/W) failed on this model in torch.export ("Invalid ranges" from its symbolic-shape
constraints on the CRF's window slicing), so it is not used.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import torch
from torch import nn

from matmap.export.models.crf_rnn import manual_softmax

OPSET = 17


class SegmenterContract(nn.Module):
    """uint8 NHWC `image` -> (`labels` uint8 [N,H,W], `probs` float32 [N,C,H,W])."""

    def __init__(self, segmenter: nn.Module):
        super().__init__()
        self.segmenter = segmenter

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = image.permute(0, 3, 1, 2).to(torch.float32)
        probs = self.segmenter.forward_probs(x)
        return probs.argmax(dim=1).to(torch.uint8), probs


class ClassifierContract(nn.Module):
    """uint8 NHWC `image` -> `probs` float32 [N,C]."""

    def __init__(self, classifier: nn.Module):
        super().__init__()
        self.classifier = classifier

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.permute(0, 3, 1, 2).to(torch.float32)
        return manual_softmax(self.classifier.calibration(self.classifier.predict(x)), dim=1)


def contract_metadata(*, arch: str, crf_iterations: int, training: str,
                      classes: tuple[str, ...] | None = None,
                      palette: tuple[tuple[int, int, int], ...] | None = None,
                      extra: dict[str, str] | None = None) -> dict[str, str]:
    """metadata_props of the contract (JSON strings), MINC classes and palette by default."""
    from matmap.mapper.classes import MINC_CLASSES, MINC_PALETTE

    classes = tuple(MINC_CLASSES if classes is None else classes)
    palette = tuple(MINC_PALETTE if palette is None else palette)
    if len(palette) != len(classes):
        raise ValueError(f"palette has {len(palette)} colours for {len(classes)} classes")
    meta = {"classes": json.dumps(list(classes)), "palette": json.dumps([list(map(int, c)) for c in palette]),
            "crf_iterations": str(int(crf_iterations)), "arch": arch, "training": " ".join(training.split())}
    meta.update(extra or {})
    return meta


def _export(module: nn.Module, path: Path, example: torch.Tensor, output_names: list[str],
            dynamic_axes: dict[str, dict[int, str]], metadata: dict[str, str]) -> Path:
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings on shape arithmetic; the graph is checked below
        torch.onnx.export(module, (example,), str(path), input_names=["image"], output_names=output_names,
                          dynamic_axes=dynamic_axes, opset_version=OPSET, do_constant_folding=True,
                          dynamo=False)
    model = onnx.load(str(path))
    merge_chained_slices(model)
    classes = json.loads(metadata["classes"])
    for output in model.graph.output:  # the tracer leaves the class axis symbolic; it is fixed
        if output.name == "probs":
            output.type.tensor_type.shape.dim[1].dim_value = len(classes)
    del model.metadata_props[:]
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def merge_chained_slices(model) -> int:
    """Rewrite Slice(Slice(x) on axes A) on axes B, A and B disjoint constants, as one Slice; returns
    how many. The TorchScript exporter emits one Slice per sliced axis and ORT copies each time:
    the final crop of `probs` [N,C,H',W'] to [N,C,H,W] would be two full-resolution copies."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    graph = model.graph
    consts = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            consts[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    uses: dict[str, int] = {}
    for node in graph.node:
        for name in node.input:
            uses[name] = uses.get(name, 0) + 1
    for output in graph.output:
        uses[output.name] = uses.get(output.name, 0) + 1
    producer = {out: node for node in graph.node for out in node.output}

    def unit_steps(node) -> bool:
        return len(node.input) < 5 or not node.input[4] or (
            node.input[4] in consts and bool(np.all(consts[node.input[4]] == 1)))

    merged = 0
    for outer in list(graph.node):
        inner = producer.get(outer.input[0]) if outer.op_type == "Slice" else None
        if inner is None or inner.op_type != "Slice" or uses.get(inner.output[0]) != 1:
            continue
        if len(inner.input) < 4 or len(outer.input) < 4 or not (unit_steps(inner) and unit_steps(outer)):
            continue
        axes_in, axes_out = consts.get(inner.input[3]), consts.get(outer.input[3])
        if axes_in is None or axes_out is None or min(axes_in.min(), axes_out.min()) < 0 \
                or set(axes_in.tolist()) & set(axes_out.tolist()):
            continue
        tag = f"{outer.output[0]}_merged"
        axes = numpy_helper.from_array(np.concatenate([axes_in, axes_out]).astype(np.int64), f"{tag}_axes")
        graph.initializer.append(axes)
        nodes = [helper.make_node("Concat", [inner.input[1], outer.input[1]], [f"{tag}_starts"], axis=0),
                 helper.make_node("Concat", [inner.input[2], outer.input[2]], [f"{tag}_ends"], axis=0),
                 helper.make_node("Slice", [inner.input[0], f"{tag}_starts", f"{tag}_ends", axes.name],
                                  list(outer.output), name=f"{outer.name}_merged")]
        at = list(graph.node).index(outer)
        graph.node.remove(outer)
        for i, node in enumerate(nodes):
            graph.node.insert(at + i, node)
        graph.node.remove(inner)
        producer.update({out: nodes[-1] for out in outer.output})
        merged += 1
    if merged:  # the replaced Slices' axes Constants are now unused
        used = {name for node in graph.node for name in node.input} | {o.name for o in graph.output}
        for node in [n for n in graph.node if n.op_type == "Constant" and n.output[0] not in used]:
            graph.node.remove(node)
        onnx.checker.check_model(model)
    return merged


def export_segmenter(model: nn.Module, path: str | Path, *, metadata: dict[str, str],
                     example_size: tuple[int, int] = (224, 288)) -> Path:
    """Write `model` (an export.models.Segmenter, CRF iterations as currently set) to `path`."""
    for key in ("classes", "palette", "crf_iterations", "arch", "training"):
        if key not in metadata:
            raise ValueError(f"metadata is missing {key!r} (contract: classes, palette, crf_iterations, arch, training)")
    if int(metadata["crf_iterations"]) != model.crf_iterations:
        raise ValueError(f"metadata crf_iterations={metadata['crf_iterations']} but the model runs "
                         f"{model.crf_iterations}")
    example = torch.randint(0, 256, (1, *example_size, 3), dtype=torch.uint8)
    axes = {"image": {0: "N", 1: "H", 2: "W"}, "labels": {0: "N", 1: "H", 2: "W"},
            "probs": {0: "N", 2: "H", 3: "W"}}
    return _export(SegmenterContract(model), Path(path), example, ["labels", "probs"], axes, metadata)


def export_classifier(model: nn.Module, path: str | Path, *, metadata: dict[str, str],
                      example_size: tuple[int, int] = (224, 224)) -> Path:
    """Write an export.models.Classifier to `path` (probs = softmax of its logits)."""
    for key in ("classes", "palette", "arch", "training"):
        if key not in metadata:
            raise ValueError(f"metadata is missing {key!r}")
    metadata = {"crf_iterations": "0", **metadata}
    example = torch.randint(0, 256, (1, *example_size, 3), dtype=torch.uint8)
    axes = {"image": {0: "N", 1: "H", 2: "W"}, "probs": {0: "N"}}
    return _export(ClassifierContract(model), Path(path), example, ["probs"], axes, metadata)


def classifier_metadata(classifier, training: str) -> dict[str, str]:
    """The contract metadata of a Classifier or a MixtureClassifier (its arch, and its experts'
    temperatures under `mixture`)."""
    extra = {**calibration_metadata(classifier.calibration),
             "test_time_flip": "1" if classifier.flip_average else "0"}
    if hasattr(classifier, "export_metadata"):
        extra.update(classifier.export_metadata())
    return contract_metadata(arch=getattr(classifier, "arch", "effnet_lite0_classifier"), crf_iterations=0,
                             training=training, extra=extra)


def calibration_metadata(calibration) -> dict[str, str]:
    """metadata_props of an OutputCalibration: `temperature`, `known_classes` (JSON names;
    every class when the calibration names none) and, when it has them, `class_temperatures`
    (JSON {name: temperature} of the known classes: the divisor of a position predicting it)."""
    from matmap.mapper.classes import MINC_CLASSES

    known = calibration.known_classes
    names = list(MINC_CLASSES) if known is None else [MINC_CLASSES[i] for i in known]
    meta = {"temperature": f"{calibration.temperature:.6g}", "known_classes": json.dumps(names)}
    if calibration.class_temperatures is not None:
        meta["class_temperatures"] = json.dumps(
            {n: round(calibration.class_temperatures[MINC_CLASSES.index(n)], 6) for n in names})
    return meta


def read_metadata(path: str | Path) -> dict[str, str]:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


def export_all(out_dir: str | Path, *, checkpoint: str | Path | None = None, arch: str = "effnet_lite0_fcn8s",
               crf_iterations: int | None = None, also_iterations: list[int] | tuple[int, ...] = (), int8: bool = False,
               calib_dir: str | Path | None = None, calib_count: int = 16, training: str | None = None,
               default_training: str = "untrained") -> list[Path]:
    """What `matmap export` does: segmenter.onnx (T=crf_iterations; None: the checkpoint's own T,
    5 without a checkpoint), fcn.onnx (T=0), classifier.onnx, optional segmenter_t{T}.onnx and
    *.int8.onnx; returns the paths written."""
    from matmap.export.models import build_classifier, build_segmenter, load_checkpoint

    out_dir = Path(out_dir)
    if int8 and calib_dir is None:
        raise ValueError("int8 export needs calib_dir (a folder of real images)")
    if checkpoint is not None:
        ckpt = load_checkpoint(checkpoint)
        segmenter = ckpt.segmenter
        if segmenter is None:
            raise ValueError(f"checkpoint {checkpoint} holds no segmenter")
        classifier = ckpt.classifier
        if classifier is None:  # classifier from the segmenter's backbone, head untrained
            classifier = build_classifier(num_classes=segmenter.num_classes, pretrained=False)
            if segmenter.backbone_name == "effnet_lite0":
                classifier.backbone.load_state_dict(segmenter.backbone.state_dict())
        training = training or ckpt.training or "trained (no recipe recorded in the checkpoint)"
    else:
        crf_iterations = 5 if crf_iterations is None else crf_iterations
        segmenter = build_segmenter(arch, crf_iterations=crf_iterations,
                                    backbone_weights="imagenet" if arch.startswith("effnet") else None)
        classifier = build_classifier()
        training = training or default_training
    segmenter.eval()
    classifier.eval()
    written: list[Path] = []
    original_t = segmenter.crf_iterations
    if crf_iterations is None:
        crf_iterations = original_t
    calibration = segmenter.calibration.config()
    try:
        for name, t in [("segmenter", crf_iterations), ("fcn", 0)] + [(f"segmenter_t{t}", t) for t in also_iterations]:
            segmenter.set_crf_iterations(t)
            own = segmenter.fcn_calibration if (t == 0 and segmenter.fcn_calibration) else calibration
            segmenter.calibration.set(**own)
            meta = contract_metadata(arch=segmenter.arch, crf_iterations=t, training=training,
                                     extra={"crf": json.dumps(_crf_summary(segmenter)),
                                            **calibration_metadata(segmenter.calibration)})
            written.append(export_segmenter(segmenter, out_dir / f"{name}.onnx", metadata=meta))
    finally:
        segmenter.set_crf_iterations(original_t)
        segmenter.calibration.set(**calibration)
    written.append(export_classifier(classifier, out_dir / "classifier.onnx",
                                     metadata=classifier_metadata(classifier, training)))
    if int8:
        from matmap.export.quantize import calibration_images, quantize_model

        seg_images = calibration_images(calib_dir, count=calib_count, size=(384, 384))
        clf_images = calibration_images(calib_dir, count=calib_count, size=(224, 224))
        for path in list(written):
            images = clf_images if path.stem == "classifier" else seg_images
            written.append(quantize_model(path, path.with_suffix(".int8.onnx"), images))
    return written


def _crf_summary(segmenter) -> dict:
    crf = segmenter.crf
    return {"grid_stride": crf.grid_stride, "window": crf.window, "spatial_radius": crf.spatial_radius,
            "theta_alpha": round(crf.theta_alpha.item(), 4), "theta_beta": round(crf.theta_beta.item(), 4),
            "theta_gamma": round(crf.theta_gamma.item(), 4)}


class CrfContract(nn.Module):
    """The CRF alone (benchmarks, oracle comparisons): `logits` float32 [N,C,H,W] + `image` uint8
    [N,H,W,3] -> (`labels` uint8 [N,H,W], `probs` float32 [N,C,H,W])."""

    def __init__(self, crf: nn.Module):
        super().__init__()
        self.crf = crf

    def forward(self, logits: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from matmap.export.models.crf_rnn import upsample_probs

        x = image.permute(0, 3, 1, 2).to(torch.float32)
        probs = upsample_probs(self.crf(x, logits=logits), x.shape[-2:])
        return probs.argmax(dim=1).to(torch.uint8), probs


def export_crf(crf: nn.Module, path: str | Path, *, example_size: tuple[int, int] = (96, 120)) -> Path:
    """Write a CrfContract graph (no metadata contract: it is not a deployable model)."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    logits = torch.randn(1, crf.num_classes, *example_size)
    image = torch.randint(0, 256, (1, *example_size, 3), dtype=torch.uint8)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(CrfContract(crf).eval(), (logits, image), str(path), input_names=["logits", "image"],
                          output_names=["labels", "probs"], opset_version=OPSET, do_constant_folding=True,
                          dynamic_axes={"logits": {0: "N", 2: "H", 3: "W"}, "image": {0: "N", 1: "H", 2: "W"},
                                        "labels": {0: "N", 1: "H", 2: "W"}, "probs": {0: "N", 2: "H", 3: "W"}},
                          dynamo=False)
    onnx.checker.check_model(str(path))
    return path
