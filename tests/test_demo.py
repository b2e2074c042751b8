"""`matmap demo` end to end (small): a real server process, a mapping session, region answers,
the overlay PNG and the semantic PLY. Accuracy is reported by the demo, not asserted here,
except that the numbers are real fractions computed over real pixels and voxels."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_demo_runs_end_to_end_and_writes_its_pictures(tmp_path, default_model_dir) -> None:
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "matmap.service.cli", "demo", "--out", str(out), "--frames", "4",
         "--width", "320", "--height", "240", "--voxel-size", "0.04"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=420)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "What is in each region?" in result.stdout

    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4
    assert len(summary["pixel_accuracy_per_frame"]) == 4
    assert all(0.0 <= a <= 1.0 for a in summary["pixel_accuracy_per_frame"])
    assert summary["voxels_compared"] > 1000
    assert 0.0 <= summary["voxel_accuracy"] <= 1.0
    regions = summary["regions"]
    assert len(regions) >= 3 and all(r["voxels"] > 0 for r in regions), regions
    assert all(0.0 <= r["confidence"] <= 1.0 for r in regions)

    overlay = cv2.imread(str(out / "overlay.png"))
    assert overlay is not None and overlay.shape[1] > overlay.shape[0] > 200
    assert overlay.std() > 10, "overlay is blank"

    cloud = o3d.t.io.read_point_cloud(str(out / "map.ply"))
    points = cloud.point.positions.numpy()
    assert points.shape[0] == summary["voxels_compared"]
    assert np.isfinite(points).all()
    header = (out / "map.ply").read_bytes()[:2000].decode("ascii", "replace")
    assert "label" in header and "confidence" in header
    assert (out / "map_view.png").stat().st_size > 10_000
