"""Random RGB-D frames for the mapper's fast-path tests (imported by test modules here)."""
from __future__ import annotations

import numpy as np

C = 7  # classes of the test maps


def random_frame(rng, probs_hw=(48, 64), depth_dtype=np.float32):
    """Depth with holes (0, NaN, beyond range), soft probs [C,h,w], colour, a pose near the
    previous ones (so later frames hit existing voxels and add new ones)."""
    depth = rng.uniform(0.8, 2.0, (48, 64)).astype(depth_dtype)
    depth[rng.random((48, 64)) < 0.1] = 0.0
    depth[rng.random((48, 64)) < 0.02] = np.nan
    depth[rng.random((48, 64)) < 0.02] = 9.0
    logits = rng.standard_normal((C,) + probs_hw).astype(np.float32) * 2.0
    probs = np.exp(logits - logits.max(axis=0))
    probs = (probs / probs.sum(axis=0)).astype(np.float32)
    color = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a = rng.uniform(-0.3, 0.3, 3)
    rx = np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])], [0, np.sin(a[0]), np.cos(a[0])]])
    rz = np.array([[np.cos(a[2]), -np.sin(a[2]), 0], [np.sin(a[2]), np.cos(a[2]), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ rx
    pose[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    return depth, probs, color, pose
