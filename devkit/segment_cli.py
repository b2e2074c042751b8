"""`matmap segment IMAGE [--depth D] [--server ADDR] [--out PNG]`.

Runs the local onnxruntime engine, or calls Segment on a server. Prints the fraction of pixels
per material (and, with --depth, the median distance of each material), and writes a label
overlay PNG with a legend (service.overlay) when --out is given.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        from matmap.service.cli_errors import INPUT, CliError
        raise CliError(f"cannot decode image {path} (PNG, JPEG, PPM, ...)", INPUT)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def run(image: Path, *, depth: Optional[Path], depth_scale: Optional[float], server: Optional[str],
        token: Optional[str], model_dir: Optional[Path], out: Optional[Path], with_crf: bool) -> dict:
    from matmap.devkit import depth_rules
    from matmap.service.cli_errors import INPUT, MODEL, CliError, require_reachable

    console = Console(width=None if sys.stdout.isatty() else 110)
    rgb = _read_rgb(image)
    scale, scale_why = depth_rules.for_depth_image(depth, depth_scale) if depth is not None else (None, "")
    network = "segmenter.onnx (with CRF-RNN)" if with_crf else "fcn.onnx (no CRF)"
    t0 = time.perf_counter()
    if server:
        require_reachable(server)
        from matmap.v1 import types_pb2
        from matmap.client import MatmapClient
        encoding = types_pb2.ENCODING_JPEG if image.suffix.lower() in (".jpg", ".jpeg") else types_pb2.ENCODING_PNG
        with MatmapClient(server, token=token) as client:
            info = client.model_info()
            result = client.segment(rgb, encoding=encoding, with_crf=with_crf)
            classes, palette = list(info.classes), [(c.r, c.g, c.b) for c in info.palette]
            labels = result.labels
        where = f"server {server}, {network}"
    else:
        from matmap.devkit.model_dir import model_dir_or_default
        from matmap.service.inference import SegmenterEngine
        engine = SegmenterEngine(model_dir_or_default(model_dir))
        if not with_crf and not engine.has_fcn:
            raise CliError(f"--no-crf needs fcn.onnx beside {engine.model_path}", MODEL)
        labels = engine.segment(rgb, with_crf=with_crf).labels
        classes, palette = engine.classes, engine.palette
        used = engine.model_path if with_crf else engine.model_path.parent / "fcn.onnx"
        where = f"local onnxruntime ({used})"
    elapsed_ms = (time.perf_counter() - t0) * 1e3

    depth_m = None
    if depth is not None:
        raw = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise CliError(f"{depth} is not a single-channel depth image", INPUT)
        if raw.shape != labels.shape:
            raw = cv2.resize(raw, (labels.shape[1], labels.shape[0]), interpolation=cv2.INTER_NEAREST)
        if raw.dtype != np.uint16:  # float depth is in metres already
            scale, scale_why = 1.0, "float depth image: metres"
        depth_m = raw.astype(np.float32) / scale

    counts = np.bincount(labels.reshape(-1), minlength=len(classes))[:len(classes)]
    console.print(f"{image.name}: {labels.shape[1]}x{labels.shape[0]} via {where} in {elapsed_ms:.0f} ms")
    if depth_m is not None:
        console.print(depth_rules.sentence(scale, scale_why))
    table = Table()
    table.add_column("material")
    table.add_column("pixels %", justify="right")
    if depth_m is not None:
        table.add_column("median depth m", justify="right")
    rows = []
    for index in np.argsort(-counts):
        if counts[index] == 0:
            break
        row = [classes[index], f"{100.0 * counts[index] / labels.size:.1f}"]
        if depth_m is not None:
            values = depth_m[(labels == index) & (depth_m > 0)]
            row.append(f"{np.median(values):.2f}" if values.size else "-")
        table.add_row(*row)
        rows.append(row)
    console.print(table)
    if out is not None:
        from matmap.devkit.overlay import blend, colorize, save_panels
        save_panels(out, [("image", rgb), ("labels", colorize(labels, palette)),
                          ("overlay", blend(rgb, labels, palette))],
                    class_names=classes, palette=palette, legend_labels=[labels], title=image.name)
        console.print(f"wrote {out}")
    return {"labels": labels, "rows": rows, "depth_scale": scale, "depth_scale_source": scale_why}
