"""ROS 2 bags in (mapper.ros_bags) and out (mapper.ros_bag_writer), built with rosbags itself."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (ros / dev extra) reads and writes ROS 2 bags")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bag_fixtures import OPTICAL, WORLD, stamp, write_rgbd_bag  # noqa: E402

from matmap.mapper.geometry import Intrinsics  # noqa: E402
from matmap.mapper.ros_bag_writer import BagWriter, read_clouds  # noqa: E402
from matmap.mapper.ros_bags import BagError, is_bag, open_bag, open_recording  # noqa: E402
from matmap.mapper.sequences import SequenceFrame, open_sequence  # noqa: E402
from matmap.mapper.tf_tree import TfLookupError, TfTree, matrix_from_tq  # noqa: E402
from matmap.mapper.voxel_map import SemanticVoxelMap  # noqa: E402

REDWOOD = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "rgbd" / "redwood_livingroom"
NAMES = [f"c{i}" for i in range(6)]


def _frames(n=3, w=32, h=24, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = [0.05 * i, 0.0, 0.0]
        depth = (1.0 + 0.5 * rng.random((h, w))).astype(np.float32)
        depth[0, :3] = 0.0
        out.append(SequenceFrame(rgb=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth_m=depth,
                                 camera_to_world=pose, timestamp=float(i), index=i))
    return out


K_SMALL = Intrinsics(32, 24, 30.0, 31.0, 15.5, 11.5)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("depth_encoding", ["16UC1", "32FC1"])
def test_bag_frames_round_trip(tmp_path, storage, depth_encoding):
    frames = _frames()
    path = write_rgbd_bag(tmp_path / "b", frames, K_SMALL, storage=storage, depth_encoding=depth_encoding)
    with open_bag(path) as seq:
        assert len(seq) == 3 and seq.intrinsics == K_SMALL and seq.has_poses and not seq.skipped
        assert (seq.world_frame, seq.camera_frame) == (WORLD, OPTICAL)
        for f, g in zip(frames, seq):
            assert np.array_equal(f.rgb, g.rgb)
            want = np.rint(f.depth_m * 1000) / 1000 if depth_encoding == "16UC1" else f.depth_m
            np.testing.assert_allclose(g.depth_m, want, atol=1e-6)
            np.testing.assert_allclose(g.camera_to_world, f.camera_to_world, atol=1e-12)
    # the storage file alone opens too (.mcap / .db3)
    storage_file = next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    assert is_bag(storage_file) and is_bag(path) and not is_bag(tmp_path)
    with open_bag(storage_file) as seq:
        assert len(seq) == 3


@pytest.mark.parametrize("encoding", ["bgr8", "mono8"])
def test_colour_encodings(tmp_path, encoding):
    frames = _frames(1)
    with open_bag(write_rgbd_bag(tmp_path / "b", frames, K_SMALL, color_encoding=encoding)) as seq:
        rgb = seq[0].rgb
    want = frames[0].rgb if encoding == "bgr8" else np.repeat(frames[0].rgb[:, :, :1], 3, axis=2)
    assert np.array_equal(rgb, want)


def test_compressed_topics(tmp_path):
    """image_transport topics: PNG colour (CompressedImage) and 16UC1 compressedDepth decode exactly."""
    frames = _frames(2)
    path = write_rgbd_bag(tmp_path / "b", frames, K_SMALL, compressed=True)
    with open_bag(path) as seq:
        assert len(seq) == 2 and seq.has_poses
        for f, g in zip(frames, seq):
            assert np.array_equal(f.rgb, g.rgb)
            np.testing.assert_allclose(g.depth_m, np.rint(f.depth_m * 1000) / 1000, atol=1e-6)


def test_time_sync_tolerance(tmp_path):
    frames = _frames(3)
    path = write_rgbd_bag(tmp_path / "b", frames, K_SMALL, skew_ns=15_000_000)  # colour 15 ms late
    with open_bag(path, tolerance_s=0.02) as seq:
        assert len(seq) == 3
    with pytest.raises(BagError, match="no frame has a colour image"):
        open_bag(path, tolerance_s=0.01)


def test_no_tf_means_no_poses_and_errors_name_the_fix(tmp_path):
    path = write_rgbd_bag(tmp_path / "b", _frames(2), K_SMALL, tf=False)
    with open_bag(path) as seq:
        assert not seq.has_poses and seq.world_frame is None
    with pytest.raises(BagError, match="no /tf"):
        open_bag(path, world_frame="map")
    with pytest.raises(BagError, match="depth topic '/nope'"):
        open_bag(path, depth_topic="/nope", color_topic="/camera/color/image_raw")
    path2 = write_rgbd_bag(tmp_path / "c", _frames(2), K_SMALL)
    with pytest.raises(BagError, match="camera frame 'lens' is not in the bag's TF tree"):
        open_bag(path2, camera_frame="lens")


def test_tf_chain_interpolates_and_refuses_far_stamps():
    tree = TfTree()
    tree.add("map", "base", 0, (0, 0, 0), (0, 0, 0, 1), static=False)
    tree.add("map", "base", 10, (1, 0, 0), (0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)), static=False)
    tree.add("base", "cam", 0, (0, 1, 0), (0, 0, 0, 1), static=True)
    mid = tree.lookup("map", "cam", 5)
    # base at t=5: x = 0.5, yaw 45 deg; cam 1 m along base's y
    np.testing.assert_allclose(mid[:3, 3], [0.5 - np.sin(np.pi / 4), np.cos(np.pi / 4), 0], atol=1e-12)
    np.testing.assert_allclose(tree.lookup("cam", "map", 5), np.linalg.inv(mid), atol=1e-12)
    assert tree.root_of("cam") == "map"
    with pytest.raises(TfLookupError, match="no sample within"):
        tree.lookup("map", "cam", 1000, tolerance_ns=5)
    np.testing.assert_allclose(tree.lookup("map", "cam", 12, tolerance_ns=5),
                               matrix_from_tq((1, 0, 0), (0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)))
                               @ matrix_from_tq((0, 1, 0), (0, 0, 0, 1)), atol=1e-12)
    with pytest.raises(TfLookupError, match="not in the TF tree"):
        tree.lookup("map", "other", 0)


def _segment(rgb):
    """A deterministic stand-in for the segmenter: class from the colour (tests the plumbing)."""
    labels = (rgb[:, :, 0].astype(np.int32) * len(NAMES)) // 256
    probs = np.full((len(NAMES),) + labels.shape, 0.02, np.float32)
    np.put_along_axis(probs, labels[None], 0.9, axis=0)
    return probs / probs.sum(axis=0, keepdims=True)


def _map(sequence):
    m = SemanticVoxelMap(NAMES, 0.02)
    for f in sequence:
        m.integrate_frame(f.depth_m, _segment(f.rgb), sequence.intrinsics, f.camera_to_world, color=f.rgb)
    return m.voxel_arrays()


@pytest.mark.shared_data
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_redwood_bag_maps_to_the_same_voxels_as_the_folder(tmp_path, storage):
    """ACCEPTANCE: a bag of the Redwood frames (colour, depth, CameraInfo, TF) maps to exactly the
    voxels the folder reader gives, and the semantic cloud written back reads back the same."""
    if not REDWOOD.is_dir():
        pytest.skip(f"{REDWOOD} is absent (shared data)")
    folder = open_sequence(REDWOOD)
    path = write_rgbd_bag(tmp_path / "redwood", list(folder), folder.intrinsics, storage=storage)
    with open_recording(path) as bag:
        assert len(bag) == len(folder) and bag.intrinsics == folder.intrinsics
        from_bag = _map(bag)
    from_folder = _map(folder)
    assert from_folder.labels.size > 10_000
    order_a, order_b = np.lexsort(from_folder.centers.T), np.lexsort(from_bag.centers.T)
    assert from_bag.labels.size == from_folder.labels.size
    assert np.array_equal(from_bag.centers[order_b], from_folder.centers[order_a])
    assert np.array_equal(from_bag.labels[order_b], from_folder.labels[order_a])
    assert np.array_equal(from_bag.observations[order_b], from_folder.observations[order_a])
    np.testing.assert_allclose(from_bag.confidence[order_b], from_folder.confidence[order_a], rtol=1e-6)

    out = tmp_path / "labelled"
    with BagWriter(out, storage=storage) as writer:
        writer.cloud("/matmap/map", stamp(0), WORLD, from_bag.centers, from_bag.colors, from_bag.labels,
                     from_bag.confidence)
    (cloud,) = read_clouds(out)
    assert np.array_equal(cloud["centers"], from_bag.centers.astype(np.float32))
    assert np.array_equal(cloud["labels"], from_bag.labels)
    assert np.array_equal(cloud["colors"], from_bag.colors)
    assert np.array_equal(cloud["confidence"], from_bag.confidence.astype(np.float32))
