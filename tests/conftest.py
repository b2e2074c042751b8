"""Shared fixtures: repo paths and the third-party data folder ../shared/data."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = (REPO_ROOT.parent / "shared" / "data").resolve()
DEFAULT_MODEL_DIR = REPO_ROOT / "deploy" / "models" / "default"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (real third-party data); skips when a clone has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (a fresh clone has no ../shared/data)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def default_model_dir() -> Path:
    if not (DEFAULT_MODEL_DIR / "segmenter.onnx").is_file():
        pytest.fail(f"the shipped default model is missing: {DEFAULT_MODEL_DIR}/segmenter.onnx")
    return DEFAULT_MODEL_DIR
