"""Constants and helpers of the client suite (not in conftest.py: a second `conftest` module
would shadow the repository's when the whole suite runs)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
MODEL_DIR = REPO_ROOT / "deploy" / "models" / "default"
WIDTH, HEIGHT = 64, 48
INTRINSICS = {"width": WIDTH, "height": HEIGHT, "fx": 60.0, "fy": 60.0, "cx": WIDTH / 2 - 0.5, "cy": HEIGHT / 2 - 0.5}


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose
