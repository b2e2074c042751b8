"""Readers for recorded RGB-D sequences: TUM RGB-D and Redwood/Open3D folders.

Redwood/Open3D layout: color/*.jpg|png, depth/*.png (16-bit, depth_scale 1000 per metre),
optional rgbd.match ("depth/x.png color/x.jpg" per line), optional trajectory.log or
odometry.log (Redwood .log: a line "i j n", then the 4x4 camera-to-world matrix), optional
camera intrinsics JSON (Open3D PinholeCameraIntrinsic: width, height, column-major
intrinsic_matrix).

TUM layout: rgb.txt and depth.txt ("timestamp filename"), optional groundtruth.txt
("timestamp tx ty tz qx qy qz qw", camera-to-world), depth_scale 5000 per metre. RGB and
depth are associated by nearest timestamp (within max_time_diff_s), poses by nearest
timestamp too. Intrinsics: a JSON in the folder, or the freiburg1/2/3 calibration guessed
from the folder name, else the ROS default (525, 525, 319.5, 239.5).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matmap.mapper.geometry import Intrinsics, depth_to_metres

TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
DEFAULT_INTRINSICS = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)


@dataclass
class SequenceFrame:
    rgb: np.ndarray                      # uint8 [H,W,3]
    depth_m: np.ndarray                  # float32 [H,W], 0 = invalid
    camera_to_world: np.ndarray | None   # float64 4x4 from the trajectory, if any
    timestamp: float                     # seconds (TUM) or frame index (Redwood)
    index: int


def read_log_trajectory(path: str | Path) -> list[np.ndarray]:
    """Redwood .log: blocks of "i j n" + 4 rows; returns the 4x4 float64 matrices in order."""
    rows = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    if len(rows) % 5:
        raise ValueError(f"{path}: a .log trajectory has 5 lines per pose, got {len(rows)} lines")
    poses = []
    for k in range(0, len(rows), 5):
        try:
            m = np.array([[float(v) for v in r] for r in rows[k + 1:k + 5]], np.float64)
        except ValueError:
            raise ValueError(f"{path}: non-numeric pose matrix near line {k + 2}") from None
        if m.shape != (4, 4):
            raise ValueError(f"{path}: pose {k // 5} is not 4x4 (line {k + 2})")
        poses.append(m)
    return poses


def write_log_trajectory(path: str | Path, poses) -> None:
    lines = []
    n = len(poses)
    for i, p in enumerate(poses):
        lines.append(f"{i} {i} {n}")
        lines += [" ".join(f"{v:.10g}" for v in row) for row in np.asarray(p)]
    Path(path).write_text("\n".join(lines) + "\n")


def quaternion_to_matrix(qx, qy, qz, qw) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], np.float64)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _read_list(path: Path) -> list[list[str]]:
    out = []
    for ln in path.read_text().splitlines():
        ln = ln.strip()
        if ln and not ln.startswith("#"):
            out.append(ln.split())
    return out


class Sequence:
    """A list of frames; images are read lazily. Iterate or index to get SequenceFrame."""

    def __init__(self, root: Path, kind: str, pairs: list[tuple[Path, Path, float]],
                 poses: list[np.ndarray | None], intrinsics: Intrinsics, depth_scale: float) -> None:
        self.root, self.kind, self.pairs, self.poses = root, kind, pairs, poses
        self.intrinsics, self.depth_scale = intrinsics, float(depth_scale)

    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def has_poses(self) -> bool:
        return all(p is not None for p in self.poses)

    def __getitem__(self, i: int) -> SequenceFrame:
        rgb_path, depth_path, stamp = self.pairs[i]
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read colour image {rgb_path}")
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise ValueError(f"cannot read depth image {depth_path}")
        if depth.ndim != 2 or depth.dtype != np.uint16:
            raise ValueError(f"{depth_path}: depth must be a 16-bit single-channel PNG, got {depth.dtype} {depth.shape}")
        k = self.intrinsics
        if depth.shape != (k.height, k.width):
            raise ValueError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]} but the "
                             f"intrinsics are {k.width}x{k.height}")
        rgb = bgr[:, :, ::-1]
        if rgb.shape[:2] != depth.shape:
            rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        return SequenceFrame(rgb=np.ascontiguousarray(rgb), depth_m=depth_to_metres(depth, self.depth_scale),
                             camera_to_world=None if self.poses[i] is None else self.poses[i].copy(),
                             timestamp=stamp, index=i)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def _find_intrinsics_json(root: Path) -> Path | None:
    for p in sorted(root.glob("*.json")):
        try:
            Intrinsics.from_json(p)
            return p
        except (ValueError, KeyError, TypeError):
            continue
    return None


def open_redwood(root: str | Path, *, intrinsics: Intrinsics | None = None, depth_scale: float = 1000.0,
                 trajectory: str | None = None) -> Sequence:
    root = Path(root)
    match = root / "rgbd.match"
    if match.exists():
        pairs = [(root / c, root / d, float(i)) for i, (d, c, *_) in enumerate(_read_list(match))]
    else:
        colors = sorted((root / "color").glob("*.jpg")) + sorted((root / "color").glob("*.png"))
        depths = sorted((root / "depth").glob("*.png"))
        if not colors or len(colors) != len(depths):
            raise ValueError(f"{root}: need color/ and depth/ with the same number of images "
                             f"(got {len(colors)} and {len(depths)})")
        pairs = [(c, d, float(i)) for i, (c, d) in enumerate(zip(colors, depths))]
    names = [trajectory] if trajectory else ["trajectory.log", "odometry.log"]
    poses: list = [None] * len(pairs)
    for name in names:
        path = root / name
        if path.exists():
            traj = read_log_trajectory(path)
            if len(traj) < len(pairs):
                raise ValueError(f"{path}: {len(traj)} poses for {len(pairs)} frames")
            poses = traj[:len(pairs)]
            break
        if trajectory:
            raise ValueError(f"{path}: trajectory file not found")
    if intrinsics is None:
        js = _find_intrinsics_json(root)
        intrinsics = Intrinsics.from_json(js) if js else DEFAULT_INTRINSICS
    return Sequence(root, "redwood", pairs, poses, intrinsics, depth_scale)


def _nearest(stamps: np.ndarray, t: float) -> int:
    i = int(np.searchsorted(stamps, t))
    cands = [j for j in (i - 1, i) if 0 <= j < stamps.size]
    return min(cands, key=lambda j: abs(stamps[j] - t))


def open_tum(root: str | Path, *, intrinsics: Intrinsics | None = None, depth_scale: float = 5000.0,
             max_time_diff_s: float = 0.02, trajectory: str | Path | None = None) -> Sequence:
    root = Path(root)
    rgb_list, depth_list = root / "rgb.txt", root / "depth.txt"
    if not rgb_list.exists() or not depth_list.exists():
        raise ValueError(f"{root}: a TUM folder needs rgb.txt and depth.txt")
    rgb = [(float(r[0]), r[1]) for r in _read_list(rgb_list)]
    depth = [(float(r[0]), r[1]) for r in _read_list(depth_list)]
    if not rgb or not depth:
        raise ValueError(f"{root}: rgb.txt or depth.txt lists no images")
    d_stamps = np.array([t for t, _ in depth])
    order = np.argsort(d_stamps)
    d_stamps, depth = d_stamps[order], [depth[i] for i in order]
    pairs = []
    for t, name in rgb:
        j = _nearest(d_stamps, t)
        if abs(d_stamps[j] - t) <= max_time_diff_s:
            pairs.append((root / name, root / depth[j][1], t))
    if not pairs:
        raise ValueError(f"{root}: no rgb/depth pair within {max_time_diff_s} s")
    poses: list = [None] * len(pairs)
    gt = root / (trajectory or "groundtruth.txt")  # TUM format: timestamp tx ty tz qx qy qz qw
    if trajectory and not gt.is_file():
        raise ValueError(f"{gt}: trajectory file not found")
    if gt.exists():
        rows = np.array([[float(v) for v in r[:8]] for r in _read_list(gt)], np.float64)
        if rows.size:
            rows = rows[np.argsort(rows[:, 0])]
            for k, (_, _, t) in enumerate(pairs):
                j = _nearest(rows[:, 0], t)
                if abs(rows[j, 0] - t) <= max(max_time_diff_s, 0.05):
                    pose = np.eye(4)
                    pose[:3, :3] = quaternion_to_matrix(*rows[j, 4:8])
                    pose[:3, 3] = rows[j, 1:4]
                    poses[k] = pose
    if intrinsics is None:
        js = _find_intrinsics_json(root)
        if js:
            intrinsics = Intrinsics.from_json(js)
        else:
            fr = next((k for k in TUM_INTRINSICS if k in root.name), None)
            intrinsics = Intrinsics(640, 480, *TUM_INTRINSICS[fr]) if fr else DEFAULT_INTRINSICS
    return Sequence(root, "tum", pairs, poses, intrinsics, depth_scale)


def open_sequence(root: str | Path, *, kind: str = "auto", intrinsics: Intrinsics | None = None,
                  depth_scale: float | None = None, trajectory: str | Path | None = None) -> Sequence:
    """Open a TUM or Redwood/Open3D folder (kind 'auto' decides by rgb.txt vs color/); a
    `trajectory` file (relative to the folder, or absolute) replaces the one found there."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"sequence folder {root} does not exist")
    if kind == "auto":
        kind = "tum" if (root / "rgb.txt").exists() else "redwood"
    if kind == "tum":
        return open_tum(root, intrinsics=intrinsics, depth_scale=depth_scale or 5000.0, trajectory=trajectory)
    if kind == "redwood":
        return open_redwood(root, intrinsics=intrinsics, depth_scale=depth_scale or 1000.0,
                            trajectory=str(trajectory) if trajectory else None)
    raise ValueError(f"sequence kind must be 'auto', 'tum' or 'redwood', got {kind!r}")
