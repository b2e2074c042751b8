"""`matmap segment` says which network ran (--no-crf runs fcn.onnx and says so) and which depth
scale it used."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from svc_tiny_model import build_model_dir, palette_image  # noqa: E402

from matmap.service.cli import app  # noqa: E402


def test_no_crf_names_fcn_and_depth_scale_is_said(tmp_path):
    model = build_model_dir(tmp_path / "model")
    image, depth = tmp_path / "tum" / "rgb" / "1.png", tmp_path / "tum" / "depth" / "1.png"
    image.parent.mkdir(parents=True)
    depth.parent.mkdir(parents=True)
    (tmp_path / "tum" / "depth.txt").write_text("")  # a TUM folder: 5000 units per metre
    cv2.imwrite(str(image), palette_image(0, 48, 64)[:, :, ::-1])
    cv2.imwrite(str(depth), np.full((48, 64), 10000, np.uint16))  # 2 m at 5000 units/m
    runner = CliRunner()
    crf = runner.invoke(app, ["segment", str(image), "--model-dir", str(model)])
    assert crf.exit_code == 0, crf.output
    assert "segmenter.onnx" in crf.output and "fcn.onnx" not in crf.output
    fcn = runner.invoke(app, ["segment", str(image), "--model-dir", str(model), "--no-crf", "--depth", str(depth)])
    assert fcn.exit_code == 0, fcn.output
    assert "fcn.onnx" in fcn.output and "segmenter.onnx" not in fcn.output
    assert "depth scale 5000 units/m (TUM layout" in fcn.output and "2.00" in fcn.output  # median depth
