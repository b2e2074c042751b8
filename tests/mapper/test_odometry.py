"""RGB-D odometry recovers a known synthetic motion; drift metrics; failure flag."""
import numpy as np

from matmap.mapper.geometry import Intrinsics
from matmap.mapper.odometry import OdometryTracker, rotation_angle_deg, trajectory_errors
from matmap.devkit.synthetic import look_at


def test_recovers_known_synthetic_motion(scene):
    k = Intrinsics(320, 240, 262.5, 262.5, 159.5, 119.5)
    p0 = look_at([1.5, -1.2, 1.2], [0.0, 0.2, 0.4])
    p1 = look_at([1.45, -1.12, 1.23], [0.02, 0.25, 0.4])   # ~9 cm and ~2 deg later
    a, b = scene.render(p0, k), scene.render(p1, k)
    tracker = OdometryTracker(k, initial_pose=p0, keyframe_translation_m=0.05)
    first = tracker.track(a.rgb, a.depth_m)
    assert first.success and first.is_keyframe
    np.testing.assert_allclose(first.camera_to_world, p0)
    r = tracker.track(b.rgb, b.depth_m)
    assert r.success and r.is_keyframe  # moved more than 5 cm
    moved = np.linalg.norm(p1[:3, 3] - p0[:3, 3])
    assert moved > 0.08
    assert np.linalg.norm(r.camera_to_world[:3, 3] - p1[:3, 3]) < 0.01
    assert rotation_angle_deg(r.camera_to_world[:3, :3].T @ p1[:3, :3]) < 0.5


def test_small_motion_is_not_a_keyframe_and_garbage_fails(scene):
    k = Intrinsics(160, 120, 131.25, 131.25, 79.5, 59.5)
    p0 = look_at([1.5, -1.2, 1.2], [0.0, 0.2, 0.4])
    p1 = look_at([1.49, -1.2, 1.2], [0.0, 0.2, 0.4])
    a, b = scene.render(p0, k), scene.render(p1, k)
    t = OdometryTracker(k, initial_pose=p0, keyframe_translation_m=0.1, keyframe_rotation_deg=10)
    t.track(a.rgb, a.depth_m)
    r = t.track(b.rgb, b.depth_m)
    assert r.success and not r.is_keyframe
    lost = t.track(np.zeros_like(a.rgb), np.zeros_like(a.depth_m))  # no depth at all
    assert not lost.success
    np.testing.assert_allclose(lost.camera_to_world, r.camera_to_world)  # keeps the last good pose
    assert t.failures == 1


def test_trajectory_errors():
    ref = [np.eye(4) for _ in range(3)]
    for i, p in enumerate(ref):
        p[0, 3] = 0.1 * i
    est = [p.copy() for p in ref]
    e = trajectory_errors(est, ref)
    assert e["ate_final_m"] < 1e-12 and e["rpe_rot_mean_deg_per_frame"] < 1e-6
    est[2][0, 3] += 0.05
    e = trajectory_errors(est, ref)
    assert abs(e["ate_final_m"] - 0.05) < 1e-12 and abs(e["reference_path_length_m"] - 0.2) < 1e-12
    assert abs(e["drift_percent_of_path"] - 25.0) < 1e-9
