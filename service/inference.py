"""onnxruntime inference of the segmenter (docs/interfaces.md model contract).

`SegmenterEngine(model_dir_or_file)` loads `segmenter.onnx` (FCN-8s + CRF-RNN) and, when
present next to it, `fcn.onnx` (the same network without the CRF, for `disable_crf`). Both
take `image` uint8 [N, H, W, 3] RGB and give `labels` uint8 [N, H, W] and `probs` float32
[N, C, H, W]. Images are resized to the working size (the paper ran at 500x500) and labels
come back at the input size with nearest-neighbour resampling. ORT threads are sized from the
CPUs the process may use (cgroup quota and affinity), since ORT's default ignores quotas.
`InferenceSession.run` is thread-safe, so one engine serves all request threads.
"""
from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import onnxruntime as ort

from matmap.service.config import usable_cpus
from matmap.service.model_knowledge import read_knowledge

log = logging.getLogger(__name__)


class ModelError(RuntimeError):
    """The model file is missing or does not follow the contract."""


@dataclass
class SegmentResult:
    labels: np.ndarray                 # uint8 [H, W] at the input size
    probs: Optional[np.ndarray]        # float32 [C, h, w] at the working size; None when not fetched
    timings: dict[str, float] = field(default_factory=dict)  # milliseconds per step

    def confidence(self) -> np.ndarray:
        """Max class probability as uint8 0..255 [H, W] at the input size (needs probs)."""
        if self.probs is None:
            raise ValueError("confidence needs the probabilities: segment(..., probs=True)")
        conf = (self.probs.max(axis=0) * 255.0 + 0.5).astype(np.uint8)
        height, width = self.labels.shape
        if conf.shape != (height, width):
            conf = cv2.resize(conf, (width, height), interpolation=cv2.INTER_NEAREST)
        return conf

    def class_fractions(self, num_classes: int) -> np.ndarray:
        """Fraction of pixels per class [num_classes] (a 256-bin histogram of the uint8 labels:
        cv2.calcHist reads them in place, where np.bincount first widens them to int64)."""
        counts = cv2.calcHist([np.ascontiguousarray(self.labels, np.uint8)], [0], None, [256], [0, 256]).ravel()
        return counts[:num_classes].astype(np.float64) / max(1, self.labels.size)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# Preferred execution providers, best first; only those this onnxruntime build has are used
# (onnxruntime-gpu in deploy/Dockerfile.gpu has CUDA; the CPU wheel has only the CPU one).
PREFERRED_PROVIDERS = ("CUDAExecutionProvider", "CPUExecutionProvider")


def available_providers() -> list[str]:
    have = set(ort.get_available_providers())
    return [p for p in PREFERRED_PROVIDERS if p in have] or ["CPUExecutionProvider"]


_ARENA_LOCK = threading.Lock()
_arena_registered = False


def share_cpu_arena() -> bool:
    """Register one CPU arena allocator with onnxruntime's process-wide environment (once),
    for every session created with `session.use_env_allocators`. Why: each session otherwise
    grows its own arena to its peak; the engine's four sessions (segmenter and fcn, for unary
    calls and for streams) held about twice the memory apart (docs/service.md, "Measured").
    Returns False when onnxruntime refuses (e.g. another arena is registered already, which
    the sessions then share)."""
    global _arena_registered
    with _ARENA_LOCK:
        if not _arena_registered:
            try:
                info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
                ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, -1, -1, -1))
                _arena_registered = True
            except Exception as exc:  # onnxruntime raises its own types
                log.warning("shared onnxruntime CPU arena not registered", extra={"fields": {"error": str(exc)}})
                return False
        return True


class _Model:
    """One ONNX file checked against the contract."""

    def __init__(self, path: Path, threads: int, spinning: bool = False) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        share_cpu_arena()
        options.add_session_config_entry("session.use_env_allocators", "1")
        # Spinning idle threads burn the cores the mapper (and the next request's decode) need:
        # with it off, a stream segmenting and integrating at once ran faster (docs/service.md, "Measured").
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(path), options, providers=available_providers())
        except Exception as exc:  # onnxruntime raises several private types
            raise ModelError(f"{path}: onnxruntime cannot load it: {exc}") from exc
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        if "image" not in inputs or inputs["image"].type != "tensor(uint8)":
            raise ModelError(f"{path}: needs a uint8 input named 'image', has {list(inputs)}")
        if not {"labels", "probs"} <= set(outputs):
            raise ModelError(f"{path}: needs outputs 'labels' and 'probs', has {outputs}")
        self.path = path
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.sha256 = _sha256(path)
        self.providers = list(self.session.get_providers())

    def run(self, batch: np.ndarray, probs: bool = True) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(labels, probs or None). probs=False fetches `labels` only: onnxruntime then copies
        no [N, C, h, w] float32 tensor out (C x h x w x 4 bytes), the main cost of a Segment call
        beyond the network itself (docs/service.md, "Transport overhead")."""
        if not probs:
            (labels,) = self.session.run(["labels"], {"image": batch})
            return labels, None
        labels, probabilities = self.session.run(["labels", "probs"], {"image": batch})
        return labels, probabilities


class SegmenterEngine:
    """Segmenter over onnxruntime: `.segment(rgb) -> SegmentResult`; `.classes`, `.palette`,
    `.metadata`, `.crf_iterations`, `.arch`, `.training`, `.model_sha256`, `.has_fcn`."""

    def __init__(self, model_dir_or_file: str | Path, *, threads: int | None = None, spinning: bool = False,
                 stream_threads: int | None = None) -> None:
        path = Path(model_dir_or_file)
        segmenter = path / "segmenter.onnx" if path.is_dir() else path
        if not segmenter.is_file():
            raise ModelError(f"no segmenter model at {segmenter}")
        self.threads = threads or usable_cpus()
        self.stream_threads = min(self.threads, stream_threads or self.threads)
        self.spinning = bool(spinning)
        self._crf = _Model(segmenter, self.threads, self.spinning)
        fcn_path = segmenter.parent / "fcn.onnx"
        self._fcn = _Model(fcn_path, self.threads, self.spinning) if fcn_path.is_file() and fcn_path != segmenter else None
        # Sessions for streams (several frames at once, stream_threads each): the same files,
        # loaded only when the thread count differs (a session's pool size is fixed at load).
        self._crf_stream, self._fcn_stream = self._crf, self._fcn
        if self.stream_threads != self.threads:
            self._crf_stream = _Model(segmenter, self.stream_threads, self.spinning)
            self._fcn_stream = None if self._fcn is None else _Model(fcn_path, self.stream_threads, self.spinning)
        self.metadata = self._crf.metadata
        self.classes, self.palette = self._parse_classes(self.metadata, segmenter)
        self.crf_iterations = int(self.metadata.get("crf_iterations", "0") or 0)
        self.arch = self.metadata.get("arch", "")
        self.training = self.metadata.get("training", "")
        try:
            self.knowledge = read_knowledge(self.metadata, self.classes)
        except ValueError as exc:
            raise ModelError(f"{segmenter}: {exc}") from exc
        self.model_sha256 = self._crf.sha256
        self.providers = self._crf.providers
        self.model_path = segmenter
        log.info("model loaded", extra={"fields": {"model": str(segmenter), "threads": self.threads,
                                                    "stream_threads": self.stream_threads,
                                                    "classes": len(self.classes), "fcn": self.has_fcn}})

    @staticmethod
    def _parse_classes(metadata: dict[str, str], path: Path) -> tuple[list[str], list[tuple[int, int, int]]]:
        try:
            classes = json.loads(metadata["classes"])
            palette = [tuple(int(c) for c in rgb) for rgb in json.loads(metadata["palette"])]
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelError(f"{path}: metadata_props 'classes'/'palette' missing or not JSON: {exc}") from exc
        if not classes or len(palette) != len(classes) or any(len(rgb) != 3 for rgb in palette):
            raise ModelError(f"{path}: {len(classes)} classes but {len(palette)} palette entries")
        return [str(c) for c in classes], palette

    @property
    def has_fcn(self) -> bool:
        return self._fcn is not None

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def run_working(self, rgb_working: np.ndarray, *, with_crf: bool = True, stream: bool = False,
                    probs: bool = True) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """The bare onnxruntime call on an image already at working size (the bench baseline):
        (labels uint8 [h, w], probs float32 [C, h, w], or None with probs=False: labels only).
        stream: on the stream sessions (stream_threads each; for frames of a stream segmented
        several at once)."""
        if stream:
            model = self._crf_stream if with_crf or self._fcn_stream is None else self._fcn_stream
        else:
            model = self._crf if with_crf or self._fcn is None else self._fcn
        labels, probabilities = model.run(np.ascontiguousarray(rgb_working[None], np.uint8), probs)
        return labels[0], None if probabilities is None else probabilities[0]

    def segment(self, rgb: np.ndarray, *, working_size: tuple[int, int] = (500, 500),
                with_crf: bool = True, stream: bool = False, probs: bool = True) -> SegmentResult:
        """Labels for an RGB uint8 [H, W, 3] image. `working_size` is (width, height); stream:
        run on the stream sessions (see run_working); probs=False: labels only (result.probs
        is None), for callers that need no probabilities or confidence."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
        if not with_crf and self._fcn is None:
            raise ModelError("disable_crf needs fcn.onnx next to segmenter.onnx")
        height, width = rgb.shape[:2]
        work_w, work_h = int(working_size[0]), int(working_size[1])
        t0 = time.perf_counter()
        if (width, height) != (work_w, work_h):
            shrink = work_w * work_h < width * height
            small = cv2.resize(rgb, (work_w, work_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        else:
            small = rgb
        t1 = time.perf_counter()
        labels_small, probabilities = self.run_working(small, with_crf=with_crf, stream=stream, probs=probs)
        t2 = time.perf_counter()
        if labels_small.shape != (height, width):
            labels = cv2.resize(labels_small, (width, height), interpolation=cv2.INTER_NEAREST)
        else:
            labels = labels_small
        t3 = time.perf_counter()
        timings = {"resize_ms": (t1 - t0) * 1e3, "inference_ms": (t2 - t1) * 1e3, "upsample_ms": (t3 - t2) * 1e3}
        return SegmentResult(labels=np.ascontiguousarray(labels, np.uint8), probs=probabilities, timings=timings)

    def warmup(self, working_size: tuple[int, int] = (500, 500)) -> float:
        """One run of each model at the working size (first runs allocate arenas); seconds."""
        t0 = time.perf_counter()
        image = np.zeros((working_size[1], working_size[0], 3), np.uint8)
        for stream in (False, True) if self.stream_threads != self.threads else (False,):
            self.run_working(image, with_crf=True, stream=stream)
            if self._fcn is not None:
                self.run_working(image, with_crf=False, stream=stream)
        return time.perf_counter() - t0
