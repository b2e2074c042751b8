"""Readers for Redwood/Open3D and TUM RGB-D folders."""
import cv2
import numpy as np
import pytest

from matmap.mapper.sequences import open_sequence, quaternion_to_matrix, read_log_trajectory, write_log_trajectory


def test_redwood_folder(redwood_dir):
    seq = open_sequence(redwood_dir)
    assert seq.kind == "redwood" and len(seq) == 5 and seq.has_poses
    k = seq.intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (640, 480, 525.0, 525.0, 319.5, 239.5)
    f = seq[2]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    raw = cv2.imread(str(redwood_dir / "depth" / "00002.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(f.depth_m, raw / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(f.camera_to_world, read_log_trajectory(redwood_dir / "trajectory.log")[2])
    assert sum(1 for _ in seq) == 5


def _write_tum(root, n=4):
    root.mkdir()
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        t = 100.0 + 0.1 * i
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((48, 64, 3), 10 * i, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t + 0.005:.6f}.png"), np.full((48, 64), 5000 + 500 * i, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        # rotation of 90 deg about z: q = (0, 0, sin 45, cos 45)
        gt_lines.append(f"{t + 0.001:.6f} {i} 2 3 0 0 0.7071067811865476 0.7071067811865476")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    (root / "camera.json").write_text('{"width": 64, "height": 48, "intrinsic_matrix": '
                                      '[50, 0, 0, 0, 51, 0, 31.5, 23.5, 1]}')


def test_tum_folder(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_tiny"
    _write_tum(root)
    seq = open_sequence(root)
    assert seq.kind == "tum" and len(seq) == 4 and seq.has_poses
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.width) == (50.0, 51.0, 64)
    f = seq[3]
    np.testing.assert_allclose(f.depth_m, (5000 + 1500) / 5000.0)
    assert f.rgb[0, 0].tolist() == [30, 30, 30] and f.timestamp == pytest.approx(100.3)
    np.testing.assert_allclose(f.camera_to_world[:3, 3], [3, 2, 3])
    np.testing.assert_allclose(f.camera_to_world[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_tum_without_calibration_guesses_freiburg(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg3_x"
    _write_tum(root, 2)
    (root / "camera.json").unlink()
    (root / "groundtruth.txt").unlink()
    seq = open_sequence(root)
    assert seq.intrinsics.fx == 535.4 and not seq.has_poses
    with pytest.raises(ValueError, match="intrinsics"):
        seq[0]  # 64x48 images do not match the 640x480 calibration


def test_log_round_trip_and_errors(tmp_path):
    poses = [np.eye(4), quaternion_to_matrix(0, 0, 0.3826834, 0.9238795)]
    poses[1] = np.vstack([np.hstack([poses[1], [[1], [2], [3]]]), [0, 0, 0, 1]])
    write_log_trajectory(tmp_path / "t.log", poses)
    back = read_log_trajectory(tmp_path / "t.log")
    np.testing.assert_allclose(back[1], poses[1], atol=1e-9)
    (tmp_path / "bad.log").write_text("0 0 1\n1 0 0 0\n")
    with pytest.raises(ValueError, match="5 lines"):
        read_log_trajectory(tmp_path / "bad.log")
    with pytest.raises(ValueError, match="does not exist"):
        open_sequence(tmp_path / "nope")
