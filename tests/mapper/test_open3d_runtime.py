"""The runtime uses open3d without its plotly/dash viewers (the image does not install them):
mapper/open3d_runtime.py lets `import open3d` succeed without them, and the TSDF and the
odometry then work. Checked in a subprocess where those packages cannot be imported."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

BLOCKED = ("dash", "plotly", "flask", "werkzeug", "nbformat", "ipywidgets", "configargparse")

PROGRAM = f"""
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {BLOCKED!r}:
            raise ImportError('blocked in this test: ' + name)
sys.meta_path.insert(0, Block())
import numpy as np
from matmap.mapper.geometry import Intrinsics
from matmap.mapper.tsdf import DenseGeometry
from matmap.mapper.odometry import OdometryTracker
k = Intrinsics(width=64, height=48, fx=60.0, fy=60.0, cx=31.5, cy=23.5)
tsdf = DenseGeometry(voxel_size_m=0.02, initial_blocks=64)
depth = np.full((48, 64), 1.0, np.float32)
rgb = np.full((48, 64, 3), 128, np.uint8)
tsdf.integrate(depth, rgb, k, np.eye(4))
OdometryTracker(k)
import open3d
viewers = sorted(m for m in sys.modules if m.split('.')[0] in {BLOCKED!r})
print('blocks', tsdf.blocks, 'viewers', viewers)
try:
    open3d.visualization.draw_plotly([])
except ImportError as exc:
    print('draw_plotly:', exc)
"""


def test_tsdf_and_odometry_work_without_the_viewer_packages():
    done = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    blocks = int(lines[0].split()[1])
    assert blocks > 0 and lines[0].endswith("viewers []")
    assert lines[1].startswith("draw_plotly: open3d's plotly/dash viewer is not installed")


def test_runtime_modules_import_open3d_only_after_open3d_runtime():
    offenders = []
    for package in ("service", "mapper"):
        for path in sorted((REPO / package).rglob("*.py")):
            if path.name == "open3d_runtime.py":
                continue
            tree = ast.parse(path.read_text())
            names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
            froms = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
            uses_open3d = any(n.split(".")[0] == "open3d" for n in names | froms)
            if uses_open3d and "matmap.mapper.open3d_runtime" not in froms:
                offenders.append(str(path.relative_to(REPO)))
            if "open3d" in names:  # the bare package: must come from open3d_runtime.load()
                offenders.append(f"{path.relative_to(REPO)} (import open3d)")
    assert not offenders, "import open3d through matmap.mapper.open3d_runtime.load(): " + ", ".join(offenders)
