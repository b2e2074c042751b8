"""Static int8 quantization (QDQ, per-channel weights) of an exported contract model.

onnxruntime.quantization does the work: `quant_pre_process` (shape inference + ORT graph
optimisation, so BatchNorm/Clip are fused before scales are chosen), then `quantize_static`
with a calibration reader over real images. Only Conv (and MatMul/Gemm) are quantized: the
CRF (every node under the `/crf/` scope, including its Gaussian and compatibility Convs), the
FCN score layers (`/head/`: uint8 logits would flip near-ties), the stem conv and the
EfficientNet linear-bottleneck projections (`_project_conv`, they feed residual sums) stay fp32,
as do depthwise convs (memory-bound, little int8 gain, and the main PTQ error source in MobileNet-like
nets). Calibration: percentile (99.999%) ranges.
Activations: uint8 asymmetric, weights: int8 symmetric per output channel (what ORT's
VNNI/AMX kernels run fastest on this CPU).
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".bmp")
# Node-name fragments kept fp32 (see the module docstring); measured on SMDRA photos with a fitted
# head: quantizing the EfficientNet projection convs too drops int8/fp32 label agreement from
# 98.6-99.4% to 97.8-99.1%.
DEFAULT_EXCLUDE = ("/crf/", "/head/", "/_conv_stem/", "_project_conv")


def calibration_images(calib_dir: str | Path, *, count: int = 16, size: tuple[int, int] = (384, 384),
                       seed: int = 0) -> list[np.ndarray]:
    """Up to `count` images (RGB uint8 [H,W,3] resized to `size` = (H, W)) found under calib_dir,
    a deterministic sample across its sub-folders."""
    import cv2

    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise FileNotFoundError(f"calib_dir: {calib_dir} is not a directory")
    files = sorted(p for p in calib_dir.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise FileNotFoundError(f"calib_dir: no images ({', '.join(IMAGE_SUFFIXES)}) under {calib_dir}")
    rng = np.random.default_rng(seed)
    picked = [files[i] for i in sorted(rng.choice(len(files), size=min(count, len(files)), replace=False))]
    images = []
    for path in picked:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        images.append(cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_AREA))
    if not images:
        raise ValueError(f"calib_dir: none of the sampled images under {calib_dir} could be decoded")
    return images


def _group(node) -> int:
    return next((a.i for a in node.attribute if a.name == "group"), 1)


class _ImageReader:
    """onnxruntime.quantization.CalibrationDataReader over uint8 NHWC images."""

    def __init__(self, images: list[np.ndarray], input_name: str = "image"):
        self._items = iter([{input_name: img[None]} for img in images])

    def get_next(self):
        return next(self._items, None)


def quantize_model(fp32_path: str | Path, int8_path: str | Path, images: list[np.ndarray], *,
                   per_channel: bool = True, op_types: tuple[str, ...] = ("Conv", "MatMul", "Gemm"),
                   exclude_scopes: tuple[str, ...] = DEFAULT_EXCLUDE, reduce_range: bool | None = None,
                   quantize_depthwise: bool = False,
                   calibration: str = "percentile") -> Path:
    """Write the int8 QDQ model of `fp32_path` to `int8_path`, keeping metadata_props."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    _METHODS = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                "entropy": CalibrationMethod.Entropy}
    if calibration not in _METHODS:
        raise ValueError(f"calibration must be one of {sorted(_METHODS)}, got {calibration!r}")

    fp32_path, int8_path = Path(fp32_path), Path(int8_path)
    if reduce_range is None:
        reduce_range = not cpu_has_vnni()
    if not images:
        raise ValueError("quantize_model needs at least one calibration image")
    int8_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        try:
            quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=False)
        except Exception as exc:  # ORT's symbolic shape inference gives up on some dynamic-H/W graphs
            # ("Incomplete symbolic shape inference", e.g. the stride-4 CRF grid); onnx's own shape
            # inference is enough for static QDQ of Conv/MatMul
            print(f"quant_pre_process: symbolic shape inference failed ({exc}); using onnx shape inference",
                  file=sys.stderr)
            for leftover in Path.cwd().glob("sym_shape_infer_temp.onnx*"):  # the failed pass's scratch file
                leftover.unlink(missing_ok=True)
            quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        graph = onnx.load(str(pre)).graph
        # the CRF's convolutions filter probabilities in [0, 1]: keep them (and the rest of the CRF) fp32
        exclude = [n.name for n in graph.node if any(key in n.name for key in exclude_scopes)]
        if not quantize_depthwise:
            exclude += [n.name for n in graph.node if n.op_type == "Conv" and _group(n) > 1]
        with contextlib.redirect_stdout(sys.stderr):  # ORT's calibrator prints progress; keep stdout for JSON
            quantize_static(str(pre), str(int8_path), _ImageReader(images), quant_format=QuantFormat.QDQ,
                            nodes_to_exclude=exclude,
                            per_channel=per_channel, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=list(op_types), calibrate_method=_METHODS[calibration],
                            reduce_range=reduce_range,
                            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
    source = onnx.load(str(fp32_path), load_external_data=False)
    model = onnx.load(str(int8_path))
    del model.metadata_props[:]
    for prop in source.metadata_props:
        entry = model.metadata_props.add()
        entry.key, entry.value = prop.key, prop.value
    entry = model.metadata_props.add()
    entry.key, entry.value = "quantization", "int8 static QDQ, per-channel weights, Conv/MatMul only, MinMax calibration"
    onnx.save(model, str(int8_path))
    return int8_path


def cpu_has_vnni() -> bool:
    """True when this x86 CPU has VNNI (avx512_vnni / avx_vnni). Without it ORT's u8s8 kernels use
    VPMADDUBSW, whose int16 accumulation can saturate; 7-bit weights (reduce_range) avoid that."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_vnni" in flags or "avx_vnni" in flags or "amx_int8" in flags


def ort_session(path: str | Path, *, threads: int | None = None):
    """CPU InferenceSession with intra-op threads from the CPUs this process may use."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or len(os.sched_getaffinity(0))
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
