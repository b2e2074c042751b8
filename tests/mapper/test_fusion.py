"""Eq. 5 in log space: closed form, floor, confidence, one measurement per voxel per frame."""
import numpy as np
import pytest

from matmap.mapper.geometry import Intrinsics
from matmap.mapper.voxel_map import SemanticVoxelMap

C = 5
NAMES = [f"c{i}" for i in range(C)]
POINT = np.array([[0.01, 0.01, 0.01]])


def measured(p, floor, conf=1.0):
    q = conf * np.asarray(p, np.float64) + (1 - conf) / C
    q = np.maximum(q, floor)
    return q / q.sum()


@pytest.mark.parametrize("storage,tol", [("float32", 1e-5), ("uint8", 2e-3)])
def test_eq5_equals_closed_form_product_of_distributions(storage, tol):
    rng = np.random.default_rng(0)
    frames = rng.dirichlet(np.ones(C), size=6).astype(np.float32)
    m = SemanticVoxelMap(NAMES, 0.02, probability_floor=1e-3, log_storage=storage)
    for p in frames:
        m.integrate_points(POINT, p[None])
    prod = np.prod([measured(p, 1e-3) for p in frames], axis=0)
    expected = prod / prod.sum()
    got = m.voxel_arrays().probabilities[0]
    np.testing.assert_allclose(got, expected, atol=tol)
    assert m.voxel_arrays().observations[0] == 6


def test_measurement_confidence_mixes_with_uniform():
    p = np.array([[0.7, 0.2, 0.05, 0.03, 0.02]], np.float32)
    m = SemanticVoxelMap(NAMES, 0.02, measurement_confidence=0.6, log_storage="float32")
    m.integrate_points(POINT, p)
    m.integrate_points(POINT, p)
    q = measured(p[0], 1e-3, 0.6)
    np.testing.assert_allclose(m.voxel_arrays().probabilities[0], q * q / (q * q).sum(), atol=1e-5)


def frames_to_recover(floor: float) -> int:
    """Label 0 seen 3 times, then 3 confident wrong frames (class 1 at 1.0), then label 0 again:
    how many correct frames until the voxel is class 0 again."""
    good = np.array([[0.8, 0.05, 0.05, 0.05, 0.05]], np.float32)
    bad = np.array([[0.0, 1.0, 0.0, 0.0, 0.0]], np.float32)
    m = SemanticVoxelMap(NAMES, 0.02, probability_floor=floor, log_storage="float32")
    for _ in range(3):
        m.integrate_points(POINT, good)
    for _ in range(3):
        m.integrate_points(POINT, bad)
    assert m.voxel_arrays().labels[0] == 1
    for n in range(1, 200):
        m.integrate_points(POINT, good)
        if m.voxel_arrays().labels[0] == 0:
            return n
    return 10**6


def test_floor_lets_a_voxel_recover_from_wrong_frames():
    with_floor = frames_to_recover(0.05)
    tiny_floor = frames_to_recover(1e-9)
    assert with_floor <= 2
    assert tiny_floor > 3 * with_floor  # without a meaningful floor, one wrong frame outweighs many
    # the floor bounds the evidence of one frame: log(max p / floor)
    m = SemanticVoxelMap(NAMES, 0.02, probability_floor=0.05, log_storage="float32")
    m.integrate_points(POINT, np.array([[0, 1.0, 0, 0, 0]], np.float32))
    post = m.voxel_arrays().probabilities[0]
    assert post.min() >= 0.05 / (1 + 4 * 0.05) - 1e-6


def test_one_measurement_per_voxel_per_frame():
    # a 10x10 image of a fronto-parallel plane 1 m away: all 100 pixels fall into one 0.5 m voxel
    k = Intrinsics(10, 10, 1000.0, 1000.0, 4.5, 4.5)
    depth = np.full((10, 10), 1.1, np.float32)
    probs = np.zeros((C, 10, 10), np.float32)
    probs[0, :, :5] = 1.0   # half the pixels say class 0
    probs[2, :, 5:] = 1.0   # half say class 2
    m = SemanticVoxelMap(NAMES, 0.5, probability_floor=1e-3, log_storage="float32")
    pose = np.eye(4)
    pose[:3, 3] = [0.25, 0.25, 0.0]  # the pixels' footprint (+-5 mm) sits inside voxel (0, 0, 2)
    stats = m.integrate_frame(depth, probs, k, pose)
    assert stats.points == 100 and stats.voxels_updated == 1 and len(m) == 1
    v = m.voxel_arrays()
    assert v.observations[0] == 1
    # one averaged measurement (0.5, 0, 0.5, 0, 0), not a product over 100 pixels
    np.testing.assert_allclose(v.probabilities[0], measured([0.5, 0, 0.5, 0, 0], 1e-3), atol=1e-5)
    m.integrate_frame(depth, probs, k, pose)
    assert m.voxel_arrays().observations[0] == 2


def test_probs_at_another_resolution_use_nearest_pixel():
    k = Intrinsics(8, 4, 1000.0, 1000.0, 3.5, 1.5)
    depth = np.full((4, 8), 1.0, np.float32)
    probs = np.zeros((C, 2, 2), np.float32)   # quadrants: classes 0, 1 / 2, 3
    probs[0, 0, 0] = probs[1, 0, 1] = probs[2, 1, 0] = probs[3, 1, 1] = 1.0
    m = SemanticVoxelMap(NAMES, 0.001, log_storage="float32")  # one voxel per pixel
    m.integrate_frame(depth, probs, k, np.eye(4))
    v = m.voxel_arrays()
    cols = np.rint(v.centers[:, 0] * 1000 / v.centers[:, 2] + 3.5).astype(int)
    rows = np.rint(v.centers[:, 1] * 1000 / v.centers[:, 2] + 1.5).astype(int)
    expected = np.where(rows < 2, np.where(cols < 4, 0, 1), np.where(cols < 4, 2, 3))
    np.testing.assert_array_equal(v.labels, expected)


def test_compact_storage_argmax_agrees_with_float32(scene):
    from matmap.mapper.classes import MINC_CLASSES
    from matmap.devkit.synthetic import corrupt_probabilities, orbit_poses
    k = Intrinsics(160, 120, 131.25, 131.25, 79.5, 59.5)
    rng = np.random.default_rng(3)
    q = SemanticVoxelMap(MINC_CLASSES, 0.03)
    f = SemanticVoxelMap(MINC_CLASSES, 0.03, log_storage="float32")
    for pose in orbit_poses(8):
        fr = scene.render(pose, k)
        p = corrupt_probabilities(fr.labels, rng)
        q.integrate_frame(fr.depth_m, p, k, pose)
        f.integrate_frame(fr.depth_m, p, k, pose)
    a, b = q.voxel_arrays(), f.voxel_arrays()
    np.testing.assert_array_equal(a.centers, b.centers)
    assert np.mean(a.labels == b.labels) >= 0.998
    err = np.abs(a.probabilities - b.probabilities)
    assert err.mean() < 1e-3 and np.percentile(err.max(axis=1), 99) < 0.02
    assert q.stats().bytes_per_voxel <= 32.0


def test_stride_reads_the_same_pixels_as_a_subsampled_frame():
    rng = np.random.default_rng(5)
    k = Intrinsics(8, 6, 20.0, 20.0, 3.5, 2.5)
    depth = rng.uniform(1.0, 2.0, size=(6, 8)).astype(np.float32)
    probs = rng.dirichlet(np.ones(C), size=(6, 8)).transpose(2, 0, 1).astype(np.float32)
    color = rng.integers(0, 256, size=(6, 8, 3), dtype=np.uint8)
    a = SemanticVoxelMap(NAMES, 0.01, log_storage="float32")
    a.integrate_frame(depth, probs, k, np.eye(4), color=color, stride=2)
    # the same pixels as an explicit point set
    from matmap.mapper.geometry import back_project
    pts, pix = back_project(depth, k, stride=2)
    b = SemanticVoxelMap(NAMES, 0.01, log_storage="float32")
    b.integrate_points(pts, probs[:, pix[:, 0], pix[:, 1]].T.copy(), color[pix[:, 0], pix[:, 1]])
    va, vb = a.voxel_arrays(), b.voxel_arrays()
    np.testing.assert_array_equal(va.centers, vb.centers)
    np.testing.assert_allclose(va.probabilities, vb.probabilities, atol=1e-5)
    np.testing.assert_array_equal(va.colors, vb.colors)
