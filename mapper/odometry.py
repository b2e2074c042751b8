"""Camera poses from RGB-D visual odometry against the last keyframe (paper section III).

Open3D's dense multi-scale RGB-D odometry (tensor API, Method.Hybrid: photometric +
geometric term) registers each new frame to the current keyframe, initialised with the last
relative motion. (The tensor API was 3x faster than the legacy compute_rgbd_odometry here and
more accurate on the Redwood frames: 3.3 mm vs 7.9 mm end error.) A frame
becomes the new keyframe when its motion from the keyframe exceeds the translation or
rotation threshold; the paper fused about 20% of the frames, which keyframe selection gives.
Tracking fails (success=False, pose = last good pose) when fewer than min_valid_fraction of
the pixels have depth, the inlier fraction (Open3D's fitness) is below min_fitness, the
result is not finite, or the motion jumps more than max_jump_m / max_jump_deg in one frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from matmap.mapper.config import FRAME_DEFAULTS as _F
from matmap.mapper.geometry import Intrinsics


@dataclass(frozen=True)
class TrackResult:
    camera_to_world: np.ndarray  # float64 4x4
    success: bool
    is_keyframe: bool


def rotation_angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r[:3, :3]) - 1) / 2, -1.0, 1.0))))


class OdometryTracker:
    """Frame-to-keyframe RGB-D odometry. track() frames in order."""

    def __init__(self, intrinsics: Intrinsics, *, initial_pose: np.ndarray | None = None,
                 keyframe_translation_m: float = _F.keyframe_translation_m,
                 keyframe_rotation_deg: float = _F.keyframe_rotation_deg,
                 min_depth: float = _F.min_depth_m, max_depth: float = _F.max_depth_m, max_depth_diff_m: float = 0.07,
                 iterations=(50, 30, 15), max_jump_m: float = 0.5, max_jump_deg: float = 30.0,
                 min_valid_fraction: float = 0.05, min_fitness: float = 0.3) -> None:
        from matmap.mapper.open3d_runtime import load as load_open3d
        o3d = load_open3d()
        import open3d.core as o3c
        if intrinsics.skew != 0.0:
            raise ValueError("OdometryTracker: Open3D odometry has no skew term (intrinsics.skew must be 0)")
        self._o3d, self._o3c = o3d, o3c
        odo = o3d.t.pipelines.odometry
        self.intrinsics = intrinsics
        self._k = o3c.Tensor(intrinsics.matrix())
        self._criteria = [odo.OdometryConvergenceCriteria(int(n)) for n in iterations]
        self._loss = odo.OdometryLossParams(depth_outlier_trunc=max_depth_diff_m)
        self._method = odo.Method.Hybrid
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.keyframe_translation_m = float(keyframe_translation_m)
        self.keyframe_rotation_deg = float(keyframe_rotation_deg)
        self.max_jump_m, self.max_jump_deg = float(max_jump_m), float(max_jump_deg)
        self.min_valid_fraction, self.min_fitness = float(min_valid_fraction), float(min_fitness)
        self.pose = np.eye(4) if initial_pose is None else np.asarray(initial_pose, np.float64).copy()
        self._key_rgbd = None
        self._key_pose = self.pose.copy()
        self._key_from_last = np.eye(4)
        self.frames = 0
        self.keyframes = 0
        self.failures = 0
        self.last_fitness = 0.0

    def _rgbd(self, color_rgb: np.ndarray, depth_m: np.ndarray):
        o3d, o3c = self._o3d, self._o3c
        k = self.intrinsics
        if depth_m.shape != (k.height, k.width) or color_rgb.shape != (k.height, k.width, 3):
            raise ValueError(f"color {color_rgb.shape} / depth {depth_m.shape} do not match intrinsics "
                             f"{k.height}x{k.width}")
        depth = np.where(np.isfinite(depth_m) & (depth_m >= self.min_depth), depth_m, 0).astype(np.float32)
        color = np.ascontiguousarray(color_rgb, dtype=np.float32) * np.float32(1.0 / 255.0)
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(color)),
                                        o3d.t.geometry.Image(o3c.Tensor(depth)))

    def _fail(self) -> TrackResult:
        self.failures += 1
        return TrackResult(self.pose.copy(), False, False)

    def track(self, color_rgb: np.ndarray, depth_m: np.ndarray) -> TrackResult:
        """Estimate this frame's camera-to-world pose. The first frame keeps initial_pose."""
        rgbd = self._rgbd(color_rgb, depth_m)
        self.frames += 1
        with np.errstate(invalid="ignore"):
            valid = float(np.mean((depth_m >= self.min_depth) & (depth_m <= self.max_depth)))
        if valid < self.min_valid_fraction:  # too little depth to register anything
            return self._fail()
        if self._key_rgbd is None:
            self._key_rgbd, self._key_pose = rgbd, self.pose.copy()
            self.keyframes += 1
            return TrackResult(self.pose.copy(), True, True)
        try:
            res = self._o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                rgbd, self._key_rgbd, self._k, self._o3c.Tensor(self._key_from_last), 1.0, self.max_depth,
                self._criteria, self._method, self._loss)
        except RuntimeError:  # Open3D raises when no correspondences remain
            return self._fail()
        key_from_cur = res.transformation.numpy().astype(np.float64)
        self.last_fitness = float(res.fitness)
        if not np.all(np.isfinite(key_from_cur)) or self.last_fitness < self.min_fitness:
            return self._fail()
        step = np.linalg.inv(self._key_from_last) @ key_from_cur
        if np.linalg.norm(step[:3, 3]) > self.max_jump_m or rotation_angle_deg(step) > self.max_jump_deg:
            return self._fail()
        self._key_from_last = key_from_cur
        self.pose = self._key_pose @ key_from_cur
        is_key = (np.linalg.norm(key_from_cur[:3, 3]) >= self.keyframe_translation_m
                  or rotation_angle_deg(key_from_cur) >= self.keyframe_rotation_deg)
        if is_key:
            self._key_rgbd, self._key_pose, self._key_from_last = rgbd, self.pose.copy(), np.eye(4)
            self.keyframes += 1
        return TrackResult(self.pose.copy(), True, is_key)


def trajectory_errors(estimated, reference) -> dict:
    """Drift of an estimated trajectory against a reference (both lists of camera-to-world 4x4).

    The estimate is expressed relative to its first pose and placed on the reference's first
    pose. Returns absolute translational error (m) and rotation error (deg) per frame (final,
    max, RMSE), and the relative pose error between consecutive frames (mean, per frame).
    """
    est = [np.asarray(p, np.float64) for p in estimated]
    ref = [np.asarray(p, np.float64) for p in reference]
    if len(est) != len(ref) or len(est) < 2:
        raise ValueError(f"need two equally long trajectories of >= 2 poses, got {len(est)} and {len(ref)}")
    align = ref[0] @ np.linalg.inv(est[0])
    est = [align @ p for p in est]
    t_err = np.array([np.linalg.norm(e[:3, 3] - r[:3, 3]) for e, r in zip(est, ref)])
    r_err = np.array([rotation_angle_deg(e[:3, :3].T @ r[:3, :3]) for e, r in zip(est, ref)])
    rpe_t, rpe_r = [], []
    for i in range(len(est) - 1):
        de = np.linalg.inv(est[i]) @ est[i + 1]
        dr = np.linalg.inv(ref[i]) @ ref[i + 1]
        d = np.linalg.inv(dr) @ de
        rpe_t.append(np.linalg.norm(d[:3, 3]))
        rpe_r.append(rotation_angle_deg(d))
    path = float(sum(np.linalg.norm(ref[i + 1][:3, 3] - ref[i][:3, 3]) for i in range(len(ref) - 1)))
    return {
        "frames": len(est),
        "reference_path_length_m": path,
        "ate_final_m": float(t_err[-1]), "ate_max_m": float(t_err.max()),
        "ate_rmse_m": float(np.sqrt(np.mean(t_err ** 2))),
        "rot_final_deg": float(r_err[-1]), "rot_max_deg": float(r_err.max()),
        "rpe_trans_mean_m_per_frame": float(np.mean(rpe_t)),
        "rpe_rot_mean_deg_per_frame": float(np.mean(rpe_r)),
        "drift_percent_of_path": float(100 * t_err[-1] / path) if path > 0 else None,
    }
