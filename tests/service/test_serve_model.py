"""`matmap serve` that cannot load its model exits non-zero with one clear line, quickly,
instead of staying NOT_SERVING forever."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def _serve(model_dir: Path, tmp_path: Path, timeout_s: float = 120.0) -> tuple[subprocess.CompletedProcess, float]:
    cmd = [sys.executable, "-m", "matmap.service.cli", "serve", "--model-dir", str(model_dir),
           "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0", "--snapshot-dir", str(tmp_path / "snap"),
           "--log-text"]
    t0 = time.monotonic()
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    return result, time.monotonic() - t0


def test_missing_model_dir_exits_4_naming_the_path(tmp_path):
    missing = tmp_path / "nonexistent" / "model"
    result, took = _serve(missing, tmp_path)
    assert result.returncode == 4, result.stderr[-2000:]  # service/cli_errors.MODEL
    lines = [line for line in result.stderr.splitlines() if line.startswith("matmap: error:")]
    assert len(lines) == 1 and str(missing) in lines[0] and "MATMAP_MODEL_DIR" in lines[0], result.stderr
    assert took < 30, f"took {took:.1f} s"


def test_corrupt_model_exits_4_after_the_load_fails(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    (model / "segmenter.onnx").write_bytes(b"not an onnx file")
    result, took = _serve(model, tmp_path)
    assert result.returncode == 4, result.stderr[-2000:]  # service/cli_errors.MODEL
    lines = [line for line in result.stderr.splitlines() if line.startswith("matmap: error:")]
    assert len(lines) == 1 and str(model) in lines[0] and "cannot load" in lines[0], result.stderr[-2000:]
    assert took < 60, f"took {took:.1f} s"


def test_outside_a_checkout_there_is_no_default_model_dir(tmp_path):
    """A non-editable install (config.py under site-packages) has no default: it must be given."""
    code = ("import sys, importlib.util\n"
            "spec = importlib.util.spec_from_file_location('cfg', sys.argv[1])\n"
            "cfg = importlib.util.module_from_spec(spec); spec.loader.exec_module(cfg)\n"
            "print(cfg.DEFAULT_MODEL_DIR)\n")
    fake = tmp_path / "site-packages" / "matmap" / "service"
    fake.mkdir(parents=True)
    src = Path(__file__).resolve().parents[2] / "service" / "config.py"
    (fake / "config.py").write_text(src.read_text())
    result = subprocess.run([sys.executable, "-c", code, str(fake / "config.py")], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "None"
